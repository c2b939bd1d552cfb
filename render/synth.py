"""One synthetic sample: pose -> crop window -> MuJoCo depth -> normals, VD-NOC, visibility.

Sample ``g`` of a dataset is a pure function of (config, g): object ``g // (P * F)``, pose
``(g // F) % P`` and scale ``g % F`` for ``P`` poses per object and ``F`` scales per pose; the
random draws come from ``default_rng([seed, object, pose])``, so any subset of samples (a shard,
a single view) is reproduced exactly anywhere.

The crop follows the paper and :mod:`render.preprocess`: centred on the projection of the mask's
3D centroid, 30 cm wide there. The centroid is predicted from the object's surface points that
face the camera and pass a coarse z-buffer, weighted by their image footprint
(:func:`render.kernels.footprint_centroid`); the window is rendered directly at S x S, and the centroid
then measured on the rendered mask; if the measured window differs from the predicted one by more
than ``RECROP_TOLERANCE_PX`` crop pixels the crop is rendered again around the measured centroid
(counted in ``stats['recrops']``).
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import ml_collections
import numpy as np

from render import kernels, packing
from render.camera import CropWindow, Intrinsics, crop_window
from render.poses import PoseSampler, ViewParams, pose_from_view
from render.preprocess import (
    NORMAL_SIGMA_PX,
    Crop,
    intrinsic_params,
    normal_radius_px,
    require_mask_pixels,
)
from render.view_scene import ObjectViewRenderer

if TYPE_CHECKING:
    from render.objects import ObjectModel

RECROP_TOLERANCE_PX = 2.0  # crop pixels (1.5 % of a 128 px crop, ~5 mm at the object)
CENTROID_CELL_PX = 3.0  # z-buffer cell of the centroid prediction, full-image pixels
CENTROID_DEPTH_TOLERANCE_M = 0.02  # a sample within this of its cell's nearest counts as seen


@dataclass(frozen=True)
class SampleIndex:
    object_index: int
    pose_index: int
    scale_index: int


def sample_index(g: int, poses_per_object: int, scales_per_pose: int) -> SampleIndex:
    per_object = poses_per_object * scales_per_pose
    return SampleIndex(
        g // per_object, (g // scales_per_pose) % poses_per_object, g % scales_per_pose
    )


def num_samples(config: ml_collections.ConfigDict, num_objects: int) -> int:
    return num_objects * config.poses_per_object * config.scales_per_pose


@dataclass(frozen=True)
class SampleSettings:
    """The config fields read for every sample, read once (a ConfigDict lookup costs ~2 us)."""

    seed: int
    poses_per_object: int
    scales_per_pose: int
    crop_size: int  # S, pixels
    crop_extent_m: float
    depth_resolution_m: float
    visibility_tolerance_m: float

    @classmethod
    def of(cls, config: ml_collections.ConfigDict) -> SampleSettings:
        return cls(**{name: config[name] for name in cls.__dataclass_fields__})


@dataclass(frozen=True)
class RenderedSample:
    """A sample as stored: its images' bytes (render.packing layout: mask, depth in units of
    ``depth_resolution_m``, normals, visible surface points) and its per-sample numbers."""

    index: SampleIndex
    view: ViewParams
    T_cam_obj: np.ndarray  # (4, 4)
    scale: np.ndarray  # (3,)
    window: CropWindow
    K_crop: np.ndarray  # (3, 3) intrinsics of the S x S crop
    vdnoc_center: np.ndarray  # (3,) eq. 1 normalisation of the mask's points, metres
    vdnoc_extent: np.ndarray  # (3,)
    images: bytes
    depth_resolution_m: float
    visible_count: int  # of the object's N surface points


@dataclass
class _Job:
    """A sample in flight through :meth:`SampleRenderer.render_batch`."""

    index: SampleIndex
    view: ViewParams
    T_cam_obj: np.ndarray
    scale: np.ndarray
    points: np.ndarray  # (N, 3) posed surface samples, camera frame
    normals: np.ndarray  # (N, 3)
    window: CropWindow
    K_crop: np.ndarray  # (3, 3) of ``window``
    depth: np.ndarray | None = None  # (S, S) metres once rendered


def posed_surface(surface: tuple[np.ndarray, np.ndarray], T_cam_obj: np.ndarray, scale: np.ndarray):
    """Camera-frame points (N, 3) and unit normals (N, 3) of canonical surface samples
    ``surface = (points, normals)`` (float64) after per-axis ``scale`` and pose ``T_cam_obj``."""
    return kernels.posed_surface(
        surface[0],
        surface[1],
        np.ascontiguousarray(T_cam_obj[:3, :3]),
        np.ascontiguousarray(T_cam_obj[:3, 3]),
        np.asarray(scale, dtype=np.float64),
    )


def visible_points(points: np.ndarray, normals: np.ndarray, crop: Crop, tolerance_m: float):
    """(N,) bool: surface points that face the camera and lie on the crop's rendered surface."""
    return kernels.visible_points(
        points, normals, crop.depth, *intrinsic_params(crop.K_crop), tolerance_m
    )


class SampleRenderer:
    """Renders samples of one dataset config. One per process (owns a GL context)."""

    def __init__(self, config: ml_collections.ConfigDict, objects: Sequence[ObjectModel]) -> None:
        self.config = config
        self.settings = SampleSettings.of(config)
        self.objects = objects
        self.camera = Intrinsics(**config.camera)
        self.K = self.camera.K
        self.sampler = PoseSampler(
            camera=self.camera,
            view_angles_deg=tuple(config.view_angles_deg),
            distance_m=tuple(config.distance_m),
            scale_range=tuple(config.scale_range),
            scales_per_pose=config.scales_per_pose,
            image_margin=config.image_margin,
        )
        self._surfaces: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._views: ObjectViewRenderer | None = None
        self._view_objects: tuple[int, ...] = ()
        self.stats: dict[str, float] = defaultdict(float)  # seconds per stage, counts
        self._pose_cache: dict[tuple[int, int], tuple[ViewParams, np.ndarray, np.ndarray]] = {}

    def surface(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Object ``k``'s canonical surface points and normals as float64 (N, 3), cached."""
        if k not in self._surfaces:
            obj = self.objects[k]
            self._surfaces[k] = (
                obj.surface_points.astype(np.float64),
                obj.surface_normals.astype(np.float64),
            )
        return self._surfaces[k]

    def use_objects(self, indices: Sequence[int]) -> None:
        """Load just these objects into the renderer (hidden ones still cost time a frame)."""
        indices = tuple(sorted(set(int(k) for k in indices)))
        if indices == self._view_objects and self._views is not None:
            return
        if self._views is not None:
            self._views.close()
        self._views = ObjectViewRenderer([self.objects[k] for k in indices], self.config.crop_size)
        self._view_objects = indices

    def objects_of(self, samples: range) -> list[int]:
        """Object indices shown by a contiguous range of samples."""
        per_object = self.config.poses_per_object * self.config.scales_per_pose
        return list(range(samples.start // per_object, (samples.stop - 1) // per_object + 1))

    def pose(self, object_index: int, pose_index: int):
        """View parameters, ``T_cam_obj`` (4, 4) and scales (F, 3) of one (object, pose)."""
        key = (object_index, pose_index)
        if key not in self._pose_cache:
            self._pose_cache.clear()  # samples come in pose order: one entry is enough
            rng = np.random.default_rng([self.settings.seed, object_index, pose_index])
            cylindrical = self.objects[object_index].symmetry == "cylindrical"
            view = self.sampler.view(rng, cylindrical)
            scales = self.sampler.scales(rng, cylindrical)
            self._pose_cache[key] = (view, pose_from_view(view, self.K), scales)
        return self._pose_cache[key]

    def _tick(self, stage: str, t0: float) -> float:
        t1 = time.perf_counter()
        self.stats[f"{stage}_s"] += t1 - t0
        return t1

    def _render_depth(self, job: _Job) -> np.ndarray:
        k = job.index.object_index
        if k not in self._view_objects:
            self.use_objects([k])
        assert self._views is not None
        local = self._view_objects.index(k)
        return self._views.depth(local, job.T_cam_obj, job.scale, job.K_crop)

    def _quantise_and_measure(self, job: _Job):
        # Quantise now, so everything derived here matches what a reader derives from storage.
        return kernels.quantise_and_measure(
            job.depth, self.settings.depth_resolution_m, *intrinsic_params(job.K_crop)
        )

    def _record(self, job: _Job) -> RenderedSample:
        """The finished sample: normals, VD-NOC normalisation, visibility and its stored bytes
        in one compiled call (:func:`render.packing.sample_record`)."""
        cfg = self.settings
        images, center, extent, count, visible = packing.sample_record(
            job.depth,
            *intrinsic_params(job.K_crop),
            NORMAL_SIGMA_PX,
            normal_radius_px(NORMAL_SIGMA_PX),
            cfg.depth_resolution_m,
            job.points,
            job.normals,
            cfg.visibility_tolerance_m,
        )
        require_mask_pixels(count)
        return RenderedSample(
            job.index,
            job.view,
            job.T_cam_obj,
            job.scale,
            job.window,
            job.K_crop,
            center,
            extent,
            images.tobytes(),
            cfg.depth_resolution_m,
            visible,
        )

    def render(self, g: int) -> RenderedSample:
        """Sample ``g`` (see :meth:`render_batch`)."""
        return self.render_batch([g])[0]

    def render_batch(self, gs: Sequence[int]) -> list[RenderedSample]:
        """Samples ``gs``, stage by stage: all poses, all renders, then all the per-pixel work.

        Batching keeps each stage's code and data warm in the CPU caches (the rasteriser's
        working set evicts everything else), which makes the whole ~1.1x faster here than
        interleaving the stages sample by sample.
        """
        cfg = self.settings
        t = time.perf_counter()
        jobs = [self._plan(g) for g in gs]
        t = self._tick("pose", t)
        for job in jobs:
            job.depth = self._render_depth(job)
        t = self._tick("render", t)
        recrop = []
        for job in jobs:
            measured, on_border, count = self._quantise_and_measure(job)
            if count and not on_border:  # a clipped mask's centroid is not the object's
                again = crop_window(measured, self.K, cfg.crop_extent_m, cfg.crop_size)
                shift = again.offset_from(job.window) * cfg.crop_size / job.window.w
                if shift > RECROP_TOLERANCE_PX:
                    job.window, job.K_crop = again, again.K_crop(self.K)
                    recrop.append(job)
        t = self._tick("measure", t)
        for job in recrop:
            job.depth = self._render_depth(job)
            self._quantise_and_measure(job)
        self.stats["recrops"] += len(recrop)
        t = self._tick("render", t)
        samples = [self._record(job) for job in jobs]
        self._tick("record", t)
        self.stats["samples"] += len(samples)
        return samples

    def _plan(self, g: int) -> _Job:
        """Pose, scale, posed surface samples and the predicted crop window of sample ``g``."""
        cfg = self.settings
        index = sample_index(g, cfg.poses_per_object, cfg.scales_per_pose)
        view, T, scales = self.pose(index.object_index, index.pose_index)
        scale = scales[index.scale_index]
        points, normals = posed_surface(self.surface(index.object_index), T, scale)
        center = kernels.footprint_centroid(
            points, normals, self.K[0, 0], CENTROID_CELL_PX, CENTROID_DEPTH_TOLERANCE_M
        )
        window = crop_window(center, self.K, cfg.crop_extent_m, cfg.crop_size)
        return _Job(index, view, T, scale, points, normals, window, window.K_crop(self.K))

    def close(self) -> None:
        if self._views is not None:
            self._views.close()
            self._views = None
