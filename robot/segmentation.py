"""Object segmentation from a depth image alone (the paper's: RANSAC table plane, points above it).

Steps of :func:`segment_object`:

1. Back-project the valid depth (``min_depth < z < max_depth``, finite) through ``K``.
2. Planes: Open3D RANSAC (``segment_plane``) on every ``ransac_stride``-th pixel in each image
   direction, repeated on what is left, up to ``max_planes`` planes that each hold at least
   ``min_plane_fraction`` of the sampled points.
3. The table is **the highest large horizontal plane**: among those planes whose normal lies within
   ``max_tilt_deg`` of the approximate ``up`` direction, the one nearest the camera along its
   normal (smallest ``d``). A floor seen beyond the table is as horizontal and may be larger, but
   lies farther below the camera; a box top or a tray is horizontal too, but holds fewer points
   than ``min_plane_fraction``. The winner is refitted by least squares to all its inliers among
   the sampled points (twice), so the plane does not depend on RANSAC's minimal sample.
4. Candidates: full-resolution points between ``min_height`` and ``max_height`` above the table
   whose projection onto the plane falls inside the convex hull of the table's inliers (plus
   ``hull_margin``): the robot's own body and whatever stands on the floor beyond the table's
   edge do not count.
5. Open3D DBSCAN on at most ``max_cluster_points`` of the candidates (an even pixel subsample);
   every candidate takes the label of its nearest clustered point within ``dbscan_eps``. The object
   is the **largest** cluster (``pick='largest'``, the default: the paper's scenes hold one object,
   and small clusters are table clutter or depth noise) or the cluster whose centroid projects
   nearest the image centre (``pick='centre'``: the head looks at the object), among clusters of
   at least ``min_object_points`` points. :func:`segment_clusters` keeps every such cluster (a
   scene of several objects; objects that touch are one cluster).

The mask is full resolution. Points within ``min_height`` (6 mm) of the table, the contact
band, are not candidates: 6 mm is about four standard deviations of the table's heights through
the head camera's sensor model (``robot/sensor.py``: 1.4 mm, robust, over the can's trial scene),
so noisy table pixels stay out (0.03 % exceed it, scattered, too few for a cluster). The object's
bottom 6 mm are lost to the band unless ``keep_bottom`` adds the band's points under the cluster
(``robot/footprint.py``).

Frames and units: OpenCV camera frame, metres. A plane is ``(a, b, c, d)`` with
``a x + b y + c z + d = 0``, ``(a, b, c)`` a unit normal pointing towards the camera, so ``d > 0``
is the camera's distance from the plane and ``n . p + d`` a point's height above it.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from render.camera import pixel_rays
from robot.footprint import bottom_points
from robot.plane import height_above, inside_table, oriented_plane, refine_plane

MIN_DEPTH_M = 0.2  # HSR head camera's range (docs/design.md section 6)
MAX_DEPTH_M = 3.0  # working range: farther returns are ignored
HSR_UP = (0.0, -1.0, 0.0)  # the image's up; HSR's neutral head tilt (-0.675 rad) is 39 deg from it


class SegmentationError(ValueError):
    """The depth image gives no object: the message names what is missing."""


@dataclass(frozen=True)
class Segmentation:
    """One object segmented from a depth image.

    Attributes:
        mask: (H, W) bool the object's pixels (full resolution).
        plane: (4,) float64 table plane ``(a, b, c, d)``, unit normal towards the camera, camera
            frame, metres.
        points: (N, 3) float64 camera-frame points of the mask's pixels, metres.
        table_inliers: full-resolution pixels within ``plane_threshold`` of the table plane.
        planes_found: planes RANSAC extracted (table, floor, walls, ...).
        candidates: points above the table and within its extent, before clustering.
        cluster_sizes: points of every DBSCAN cluster, largest first (noise excluded).
    """

    mask: np.ndarray
    plane: np.ndarray
    points: np.ndarray
    table_inliers: int
    planes_found: int
    candidates: int
    cluster_sizes: tuple[int, ...]

    @property
    def clusters(self) -> int:
        """Number of DBSCAN clusters found among the candidates."""
        return len(self.cluster_sizes)


def valid_points(
    depth: np.ndarray, K: np.ndarray, min_depth: float, max_depth: float
) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) bool valid pixels and (H, W, 3) float64 camera-frame points (metres) of ``depth``."""
    finite = np.isfinite(depth)
    z = np.where(finite, depth, 0.0).astype(np.float64)
    valid = finite & (z > min_depth) & (z < max_depth)
    return valid, pixel_rays(K, *depth.shape) * z[..., None]


def _cloud(points: np.ndarray):
    import open3d as o3d

    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points)))


def ransac_planes(
    points: np.ndarray,
    *,
    threshold: float,
    iterations: int,
    max_planes: int,
    min_inliers: int,
    seed: int,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Planes found one after another by Open3D RANSAC, each on the points the previous left.

    Args:
        points: (N, 3) camera-frame points, metres.
        threshold: inlier distance, metres. iterations: RANSAC iterations a plane.
        max_planes: most planes to extract. min_inliers: a plane with fewer inliers ends the
            search. seed: Open3D's global random seed, set before each plane.

    Returns:
        [(plane (4,) oriented towards the camera, inlier indices into ``points``)], in the order
        found (largest first, as RANSAC takes the best plane each time).
    """
    import open3d as o3d

    remaining = np.arange(len(points))
    planes: list[tuple[np.ndarray, np.ndarray]] = []
    while len(planes) < max_planes and len(remaining) >= max(min_inliers, 3):
        o3d.utility.random.seed(seed + len(planes))
        model, inliers = _cloud(points[remaining]).segment_plane(threshold, 3, iterations)
        inliers = np.asarray(inliers, dtype=np.int64)
        if len(inliers) < min_inliers:
            break
        model = np.asarray(model, dtype=np.float64)
        planes.append((oriented_plane(model[:3], float(model[3])), remaining[inliers]))
        remaining = np.delete(remaining, inliers)
    return planes


def choose_table(
    planes: list[tuple[np.ndarray, np.ndarray]], up: np.ndarray, max_tilt_deg: float
) -> tuple[np.ndarray, np.ndarray] | None:
    """The highest horizontal plane: normal within ``max_tilt_deg`` of ``up`` (3,), smallest
    ``d`` (nearest the camera). None when no plane is horizontal."""
    up = np.asarray(up, dtype=np.float64) / np.linalg.norm(up)
    cos_tilt = np.cos(np.radians(max_tilt_deg))
    horizontal = [p for p in planes if p[0][:3] @ up >= cos_tilt]
    return min(horizontal, key=lambda p: p[0][3]) if horizontal else None


def even_subsample(count: int, limit: int) -> np.ndarray:
    """Indices of at most ``limit`` of ``count`` items, evenly spaced (deterministic)."""
    if count <= limit:
        return np.arange(count)
    return np.linspace(0, count - 1, limit).round().astype(np.int64)


def dbscan_labels(points: np.ndarray, eps: float, min_points: int, max_points: int) -> np.ndarray:
    """(N,) int cluster labels of (N, 3) points (-1 = noise), by Open3D DBSCAN on at most
    ``max_points`` of them; the others take their nearest clustered point's label within
    ``eps`` metres."""
    subset = even_subsample(len(points), max_points)
    labels_subset = np.asarray(_cloud(points[subset]).cluster_dbscan(eps, min_points))
    if len(subset) == len(points):
        return labels_subset
    clustered = labels_subset >= 0
    if not clustered.any():
        return np.full(len(points), -1)
    distance, nearest = cKDTree(points[subset][clustered]).query(points, distance_upper_bound=eps)
    labels = np.full(len(points), -1)
    found = np.isfinite(distance)
    labels[found] = labels_subset[clustered][nearest[found]]
    return labels


def pick_cluster(
    labels: np.ndarray,
    points: np.ndarray,
    K: np.ndarray,
    image_size: tuple[int, int],
    pick: str,
    min_points: int,
) -> int | None:
    """Label of the object cluster among clusters of at least ``min_points``: the largest
    (``pick='largest'``) or the one whose centroid projects nearest the image centre
    (``pick='centre'``); None when no cluster is large enough."""
    ids, sizes = np.unique(labels[labels >= 0], return_counts=True)
    ids = ids[sizes >= min_points]
    if len(ids) == 0:
        return None
    if pick == "largest":
        return int(ids[np.argmax([np.sum(labels == i) for i in ids])])
    height, width = image_size
    centre = np.array([width / 2, height / 2])

    def offset(label: int) -> float:
        c = points[labels == label].mean(axis=0)
        uv = (K @ c)[:2] / c[2]
        return float(np.linalg.norm(uv - centre))

    return int(min(ids, key=offset))


def _check_inputs(depth: np.ndarray, K: np.ndarray, pick: str) -> tuple[np.ndarray, np.ndarray]:
    depth = np.asarray(depth)
    K = np.asarray(K, dtype=np.float64)
    if depth.ndim != 2:
        raise SegmentationError(f"depth must be an (H, W) image in metres, got shape {depth.shape}")
    if not np.issubdtype(depth.dtype, np.floating):
        raise SegmentationError(
            f"depth must be float metres (0 = no return), got dtype {depth.dtype}; "
            "divide uint16 millimetres by 1000"
        )
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise SegmentationError(f"K must be a (3, 3) pinhole matrix, got {K.tolist()}")
    if pick not in ("largest", "centre"):
        raise SegmentationError(f"pick must be 'largest' or 'centre', got {pick!r}")
    return depth, K


@dataclass(frozen=True)
class TableView:
    """The table found in a depth image (camera frame, metres).

    Attributes:
        valid: (H, W) bool pixels of valid depth. points: (N, 3) their points, row-major.
        plane: (4,) the table plane. table_inliers: pixels within the inlier distance of it.
        planes_found: planes RANSAC extracted. above: (N,) bool candidates above the table.
        K: (3, 3) the image's intrinsics.
        bottom_band: ``min_height`` where the band's points under a cluster join its mask
            (``keep_bottom``), else None.
    """

    valid: np.ndarray
    points: np.ndarray
    plane: np.ndarray
    table_inliers: int
    planes_found: int
    above: np.ndarray
    K: np.ndarray
    bottom_band: float | None = None

    def segmentation(self, chosen: np.ndarray, sizes: tuple[int, ...]) -> Segmentation:
        """The :class:`Segmentation` of the candidates ``chosen`` ((C,) bool over the ``above``
        points, C = ``above.sum()``) with the clusters' ``sizes``."""
        object_points = np.zeros(len(self.points), dtype=bool)
        object_points[np.flatnonzero(self.above)[chosen]] = True
        if self.bottom_band is not None:
            object_points |= bottom_points(
                self.points, self.valid, self.K, self.plane, object_points, self.bottom_band
            )
        mask = np.zeros(self.valid.shape, dtype=bool)
        mask[self.valid] = object_points
        return Segmentation(
            mask=mask,
            plane=self.plane,
            points=self.points[object_points],
            table_inliers=self.table_inliers,
            planes_found=self.planes_found,
            candidates=int(self.above.sum()),
            cluster_sizes=sizes,
        )


def find_table(
    depth: np.ndarray,
    K: np.ndarray,
    *,
    rng_seed: int,
    min_depth: float,
    max_depth: float,
    up: tuple[float, float, float],
    max_tilt_deg: float,
    ransac_stride: int,
    plane_threshold: float,
    ransac_iterations: int,
    max_planes: int,
    min_plane_fraction: float,
    min_height: float,
    max_height: float,
    hull_margin: float,
    keep_bottom: bool,
) -> TableView:
    """Steps 1-4 of the module docstring: the table plane and the candidate points above it
    (arguments as :func:`segment_object`'s).

    Raises:
        SegmentationError: no valid depth, no plane, or no horizontal plane.
    """
    valid, cloud = valid_points(depth, K, min_depth, max_depth)
    if valid.sum() < 3:
        raise SegmentationError(
            f"no valid depth: {int(valid.sum())} pixels in the working range "
            f"{min_depth}-{max_depth} m (all zero, NaN or out of range?)"
        )
    sampled = np.zeros_like(valid)
    sampled[::ransac_stride, ::ransac_stride] = True
    sample_points = cloud[valid & sampled]
    planes = ransac_planes(
        sample_points,
        threshold=plane_threshold,
        iterations=ransac_iterations,
        max_planes=max_planes,
        min_inliers=max(int(min_plane_fraction * len(sample_points)), 3),
        seed=rng_seed,
    )
    if not planes:
        raise SegmentationError(
            f"no plane found: RANSAC found no plane holding {min_plane_fraction:.0%} of "
            f"{len(sample_points)} sampled points (threshold {plane_threshold} m)"
        )
    table = choose_table(planes, np.asarray(up), max_tilt_deg)
    if table is None:
        normals = ", ".join(np.array2string(p[0][:3], precision=2) for p in planes)
        raise SegmentationError(
            f"no horizontal plane: {len(planes)} planes found (normals {normals}), none within "
            f"{max_tilt_deg} degrees of up {tuple(up)}; pass the camera's up direction"
        )
    plane, sample_inliers = refine_plane(table[0], sample_points, plane_threshold)
    points = cloud[valid]
    height = height_above(points, plane)
    inliers = np.abs(height) < plane_threshold
    above = (height > min_height) & (height < max_height)
    above[above] = inside_table(points[above], sample_points[sample_inliers], plane, hull_margin)
    bottom = min_height if keep_bottom else None
    found = (int(inliers.sum()), len(planes))
    return TableView(valid, points, plane, *found, above, K, bottom)


def segment_object(
    depth: np.ndarray,
    K: np.ndarray,
    *,
    rng_seed: int = 0,
    min_depth: float = MIN_DEPTH_M,
    max_depth: float = MAX_DEPTH_M,
    up: tuple[float, float, float] = HSR_UP,
    max_tilt_deg: float = 60.0,
    ransac_stride: int = 4,
    plane_threshold: float = 0.01,
    ransac_iterations: int = 500,
    max_planes: int = 3,
    min_plane_fraction: float = 0.08,
    min_height: float = 0.006,
    max_height: float = 0.5,
    hull_margin: float = 0.01,
    keep_bottom: bool = False,
    dbscan_eps: float = 0.02,
    dbscan_min_points: int = 10,
    max_cluster_points: int = 1500,
    min_object_points: int = 50,
    pick: str = "largest",
) -> Segmentation:
    """Segment the object standing on the table in a depth image (module docstring).

    Args:
        depth: (H, W) float depth in metres, 0 (or NaN) where there is no return.
        K: (3, 3) intrinsics of ``depth``.
        rng_seed: Open3D RANSAC's seed (results are reproducible for a given seed).
        min_depth, max_depth: working range of depths, metres.
        up: approximate camera-frame up (3,); the table's normal must lie within
            ``max_tilt_deg`` of it (the default accepts head tilts down to 60 degrees).
        ransac_stride: RANSAC sees every ``ransac_stride``-th pixel in each direction.
        plane_threshold: plane inlier distance, metres.
        ransac_iterations: RANSAC iterations a plane. max_planes: planes extracted at most.
        min_plane_fraction: a plane needs this fraction of the sampled points.
        min_height, max_height: object points lie this high above the table, metres.
        hull_margin: the table's extent (convex hull of its inliers) grown by this, metres.
        keep_bottom: add the contact band's points under the cluster (``robot/footprint.py``).
        dbscan_eps, dbscan_min_points: DBSCAN's neighbourhood radius (metres) and density.
        max_cluster_points: DBSCAN runs on at most this many candidates (even subsample).
        min_object_points: the smallest cluster that counts as an object (full resolution).
        pick: 'largest' or 'centre' (module docstring).

    Returns:
        the :class:`Segmentation`.

    Raises:
        SegmentationError: bad input, no valid depth, no plane, no horizontal plane, nothing above
            the table, or no cluster large enough (the message says which and what to try).
    """
    depth, K = _check_inputs(depth, K, pick)
    options = locals()  # the arguments, find_table's among them
    view = find_table(depth, K, **{name: options[name] for name in _TABLE_ARGS})
    if not view.above.any():
        raise SegmentationError(
            f"nothing above the table: no point {min_height}-{max_height} m above the table "
            f"plane within its extent ({view.table_inliers} table pixels)"
        )
    above = view.points[view.above]
    labels = dbscan_labels(above, dbscan_eps, dbscan_min_points, max_cluster_points)
    _, sizes = np.unique(labels[labels >= 0], return_counts=True)
    chosen = pick_cluster(labels, above, K, depth.shape, pick, min_object_points)
    if chosen is None:
        raise SegmentationError(
            f"nothing above the table: {len(above)} points above it, but no DBSCAN cluster "
            f"of {min_object_points} or more (eps {dbscan_eps} m); clusters: {sorted(sizes)[::-1]}"
        )
    return view.segmentation(labels == chosen, tuple(int(n) for n in sorted(sizes, reverse=True)))


def segment_clusters(
    depth: np.ndarray,
    K: np.ndarray,
    *,
    dbscan_eps: float = 0.02,
    dbscan_min_points: int = 10,
    max_cluster_points: int = 1500,
    min_object_points: int = 50,
    **table: Any,
) -> list[Segmentation]:
    """Every object cluster on the table, largest first, from depth alone (steps 1-5 of the
    module docstring, keeping every DBSCAN cluster of at least ``min_object_points``):
    objects that touch, seen from the camera, are one cluster, as on a real robot.

    Args: as :func:`segment_object` (``table``: its steps 1-4 keyword arguments, ``rng_seed``
    included; ``max_cluster_points`` applies to all clusters together).

    Returns:
        one :class:`Segmentation` a cluster (the same plane; ``cluster_sizes`` every cluster's).

    Raises:
        SegmentationError: bad input, no valid depth, no plane, or no horizontal plane (an
            empty table gives an empty list).
    """
    depth, K = _check_inputs(depth, K, "largest")
    view = find_table(depth, K, **(table_defaults() | table))
    if not view.above.any():
        return []
    above = view.points[view.above]
    labels = dbscan_labels(above, dbscan_eps, dbscan_min_points, max_cluster_points)
    ids, sizes = np.unique(labels[labels >= 0], return_counts=True)
    order = np.argsort(-sizes, kind="stable")
    all_sizes = tuple(int(n) for n in sizes[order])
    return [
        view.segmentation(labels == ids[k], all_sizes)
        for k in order
        if sizes[k] >= min_object_points
    ]


def table_defaults() -> dict[str, Any]:
    """:func:`segment_object`'s defaults of :func:`find_table`'s keyword arguments."""
    parameters = inspect.signature(segment_object).parameters
    return {name: parameters[name].default for name in _TABLE_ARGS}


_TABLE_ARGS = tuple(inspect.signature(find_table).parameters)[2:]  # its keyword arguments
