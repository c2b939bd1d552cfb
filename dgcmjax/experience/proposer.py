"""Grasp proposals from experience: depth + mask + intrinsics -> scored 6-D grasps.

The paper's pipeline (Fig. "grasp proposal"): preprocess the view (the very crop, normals and
VD-NOC code of ``render/``), encode f_i, retrieve the k nearest experiences by descriptor
distance, decode V_{i;e} for each, transfer each experience's grasp (:mod:`dgcmjax.experience.transfer`),
cluster (:mod:`dgcmjax.experience.clustering`), then open each cluster's mean grasp as wide as its
narrowest member, widened until both fingers land in free space (:func:`refit_widths`). The
clustering's own width, its widest member's, let the openings grow with every success stored as
experience. Works with either inference backend and any experience store with ``knn`` and
``get_many`` (the on-disk ``ExperienceDB`` or :class:`MemoryExperiences`).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from dgcmjax.experience.clustering import GraspCluster, cluster_grasps
from dgcmjax.experience.icp import PointTree
from dgcmjax.experience.record import Experience
from dgcmjax.experience.transfer import (
    DEFAULT_SETTINGS,
    GraspProposal,
    TransferFailure,
    TransferSettings,
    fitted_width,
    transfer_grasp,
)
from render.preprocess import MAX_OBJECT_DEPTH_M, Crop, preprocess

NEAREST_K = 10  # paper: experiences retrieved per input
RETRIEVE_ATTEMPTS = 3  # searches a proposal makes while other processes remove what it found


def refit_widths(
    clusters: Sequence[GraspCluster],
    proposals: Sequence[GraspProposal],
    object_points: np.ndarray,
    settings: TransferSettings = DEFAULT_SETTINGS,
) -> list[GraspCluster]:
    """The clusters, each opened as wide as its narrowest member and widened until both fingers
    land in free space at the cluster's mean pose (:func:`dgcmjax.experience.transfer.fitted_width` on the
    input's (N, 3) camera-frame object points, metres)."""
    return [
        dataclasses.replace(
            c,
            width=fitted_width(
                object_points,
                c.T_cam_grasp,
                min(proposals[k].width for k in c.members),
                settings,
            ),
        )
        for c in clusters
    ]


def within_range(T_cam_grasp: np.ndarray) -> bool:
    """Whether a (4, 4) grasp's origin lies within a depth camera's range of the camera
    (``render.preprocess.MAX_OBJECT_DEPTH_M``); a grasp beyond it cannot be on the object seen."""
    return bool(np.linalg.norm(T_cam_grasp[:3, 3]) <= MAX_OBJECT_DEPTH_M)


class ExperienceStore(Protocol):
    def knn(self, query: np.ndarray, k: int = NEAREST_K) -> tuple[np.ndarray, np.ndarray]: ...

    def get_many(self, ids: Sequence[int]) -> list[Experience]: ...


class MemoryExperiences:
    """An in-memory experience store (experiments, tests); same retrieval as the database."""

    def __init__(self) -> None:
        self.rows: list[Experience] = []
        self.index = None  # a DescriptorIndex once the first group is added

    def add_group(self, rows: Sequence[Experience]) -> list[int]:
        from dgcmjax.experience.knn import DescriptorIndex

        first = len(self.rows)
        ids = list(range(first, first + len(rows)))
        for row, i in zip(rows, ids, strict=True):
            row.id, row.group = i, first
        self.rows.extend(rows)
        descriptors = np.stack([r.descriptor for r in rows]).astype(np.float32)
        if self.index is None:
            self.index = DescriptorIndex(descriptors, np.asarray(ids, np.int64))
        else:
            self.index.append(descriptors, np.asarray(ids, np.int64))
        return ids

    def knn(self, query: np.ndarray, k: int = NEAREST_K) -> tuple[np.ndarray, np.ndarray]:
        """(k,) ids and distances of the nearest rows (empty when nothing is stored)."""
        if self.index is None:
            return np.zeros(0, np.int64), np.zeros(0, np.float32)
        ids, distances = self.index.search(np.asarray(query, np.float32)[None], k)
        return ids[0], distances[0]

    def get_many(self, ids: Sequence[int]) -> list[Experience]:
        return [self.rows[int(i)] for i in ids]

    def __len__(self) -> int:
        return len(self.rows)


@dataclass
class ProposalResult:
    """Everything one query produced (for drawing, evaluation and timing).

    Attributes:
        crop: the input's preprocessed crop. descriptor: (D,) f_i.
        neighbour_ids, neighbour_distances: (k,) retrieved experiences, nearest first.
        experiences: the retrieved rows. predicted: (k, S, S, 3) V_{i;e} per experience.
        proposals: the transferred grasps; failures: experiences that gave none, and why.
        clusters: the proposals clustered, best (highest summed score) first.
        timings_ms: milliseconds per stage.
    """

    crop: Crop
    descriptor: np.ndarray
    neighbour_ids: np.ndarray
    neighbour_distances: np.ndarray
    experiences: list[Experience]
    predicted: np.ndarray
    proposals: list[GraspProposal]
    failures: list[TransferFailure]
    clusters: list[GraspCluster]
    timings_ms: dict[str, float] = field(default_factory=dict)

    @property
    def best(self) -> GraspCluster | None:
        return self.clusters[0] if self.clusters else None

    @property
    def nearest_distance(self) -> float:
        """||f_i - f_e|| of the nearest experience (inf with an empty database)."""
        return float(self.neighbour_distances[0]) if len(self.neighbour_distances) else np.inf


class GraspProposer:
    """``propose(depth, mask, K)`` with a loaded model and an experience store."""

    def __init__(
        self,
        model,
        store: ExperienceStore,
        k: int = NEAREST_K,
        settings: TransferSettings = DEFAULT_SETTINGS,
    ) -> None:
        self.model, self.store, self.k, self.settings = model, store, k, settings

    def decoder_inputs(
        self, experiences: Sequence[Experience]
    ) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
        """(f_e (k, D), c_e (k, D), VD-NOC skips) of the experiences: cached or recomputed."""
        f_e = np.stack([e.descriptor for e in experiences]).astype(np.float32)
        if all(e.code is not None and e.skips is not None for e in experiences):
            c_e = np.stack([e.code for e in experiences])
            skips = [np.stack([e.skips[level] for e in experiences]) for level in range(5)]
            return f_e, c_e, skips
        c_e, skips = self.model.encode_vdnoc(np.stack([e.vdnoc for e in experiences]))
        return f_e, c_e, skips

    def retrieve(self, descriptor: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[Experience]]:
        """(ids (k,), distances (k,), rows) of the ``k`` experiences nearest the (D,)
        ``descriptor``. A search is made again when rows it found were removed before they were
        read (another process's ``experience_db remove``); the search then sees the removal."""
        attempts = RETRIEVE_ATTEMPTS
        while True:
            ids, distances = (np.asarray(a).reshape(-1) for a in self.store.knn(descriptor, self.k))
            try:
                return ids, distances, self.store.get_many(ids)
            except KeyError:
                attempts -= 1
                if not attempts:
                    raise

    def propose(self, depth: np.ndarray, mask: np.ndarray, K: np.ndarray) -> ProposalResult:
        """Scored grasps for the object ``mask`` of a depth image (see the module docstring).

        Args:
            depth: (H, W) float metres or uint16 millimetres. mask: (H, W) bool object pixels.
            K: (3, 3) intrinsics or (fx, fy, cx, cy).

        Raises:
            render.preprocess.PreprocessError: bad input (the message says what to fix).
        """
        timings: dict[str, float] = {}
        t = time.perf_counter()

        def tick(stage: str) -> None:
            nonlocal t
            now = time.perf_counter()
            timings[stage] = (now - t) * 1e3
            t = now

        crop = preprocess(depth, mask, K, size=self.model.config.crop_size)
        tick("preprocess")
        f_i, geometry_skips = self.model.encode_geometry(crop.normals[None])
        tick("encode")
        ids, distances, experiences = self.retrieve(f_i[0])
        tick("retrieve")
        S = crop.mask.shape[0]
        predicted = np.zeros((0, S, S, 3), np.float32)
        if experiences:
            f_e, c_e, vdnoc_skips = self.decoder_inputs(experiences)
            predicted = self.model.decode(f_i, f_e, c_e, geometry_skips, vdnoc_skips)
        tick("decode")
        proposals, failures = [], []
        tree = PointTree(crop.points[crop.mask])  # every transfer's ICPs and agreement share it
        for e, d, v in zip(experiences, distances, predicted, strict=True):
            out = transfer_grasp(crop.points, crop.mask, v, e, float(d), self.settings, tree)
            if isinstance(out, GraspProposal) and not within_range(out.T_cam_grasp):
                out = TransferFailure("too-far", e.id)
            (proposals if isinstance(out, GraspProposal) else failures).append(out)
        tick("transfer")
        clusters = cluster_grasps(
            [p.T_cam_grasp for p in proposals],
            [p.width for p in proposals],
            [p.score for p in proposals],
        )
        clusters = refit_widths(clusters, proposals, crop.points[crop.mask], self.settings)
        tick("cluster")
        return ProposalResult(
            crop,
            f_i[0],
            ids,
            distances,
            experiences,
            predicted,
            proposals,
            failures,
            clusters,
            timings,
        )
