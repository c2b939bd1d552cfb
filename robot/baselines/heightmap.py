"""The HAF-like height-map baseline (:func:`heightmap_grasps`): top grasps at the height map's
maxima and front grasps."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.ndimage import maximum_filter
from scipy.spatial import ConvexHull, QhullError

from robot.baselines.hand import (
    CHECK_VOXEL_M,
    HAND,
    SEARCH_VOXEL_M,
    Candidate,
    HandFit,
    HandModel,
    finish,
    fit_two_pass,
    make_poses,
    perpendicular,
    voxel_thin,
)
from robot.segmentation import height_above

HAF_SATURATION = 0.5  # HAF features at or above this count fully (the 1 cm grid aliases above)


@dataclass(frozen=True)
class HeightMap:
    """Heights of a cloud over the table on a grid.

    The table frame: ``origin`` (3,) the object's centroid projected onto the table, ``axes``
    (3, 3) columns e1 (horizontal, from the camera towards the object), e2 = up x e1, up (the
    plane's normal). Cell (i, j) covers e1 in ``u0 + [i, i + 1) * cell`` and e2 in
    ``v0 + [j, j + 1) * cell``; ``heights`` (I, J) holds the highest point in it (metres, 0
    where there is none: the table, or space the camera does not see).
    """

    heights: np.ndarray
    origin: np.ndarray
    axes: np.ndarray
    u0: float
    v0: float
    cell: float

    def sample(self, uv: np.ndarray) -> np.ndarray:
        """(...,) heights at table-frame coordinates (..., 2) (nearest cell; 0 off the grid)."""
        i = np.floor((uv[..., 0] - self.u0) / self.cell).astype(np.int64)
        j = np.floor((uv[..., 1] - self.v0) / self.cell).astype(np.int64)
        inside = (i >= 0) & (i < self.heights.shape[0]) & (j >= 0) & (j < self.heights.shape[1])
        values = self.heights[
            np.clip(i, 0, self.heights.shape[0] - 1), np.clip(j, 0, self.heights.shape[1] - 1)
        ]
        return np.where(inside, values, 0.0)

    def to_camera(self, uv: np.ndarray, height: np.ndarray) -> np.ndarray:
        """(N, 3) camera-frame points of table-frame (N, 2) coordinates at (N,) heights."""
        return self.origin + uv @ self.axes[:, :2].T + height[:, None] * self.axes[:, 2]


def table_frame(points: np.ndarray, plane: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(3,) origin (the centroid projected onto the table) and (3, 3) axes [e1, e2, up] (module
    :class:`HeightMap`) of (N, 3) camera-frame points."""
    up = plane[:3]
    centroid = points.mean(axis=0)
    origin = centroid - height_above(centroid[None], plane)[0] * up
    forward = centroid - (centroid @ up) * up  # from the camera, horizontal
    if np.linalg.norm(forward) < 1e-6:
        forward = perpendicular(np.array([0.0, 0.0, 1.0]), up, np.array([1.0, 0.0, 0.0]))
    e1 = forward / np.linalg.norm(forward)
    return origin, np.column_stack([e1, np.cross(up, e1), up])


def height_map(points: np.ndarray, plane: np.ndarray, cell: float, margin: float) -> HeightMap:
    """:class:`HeightMap` of (N, 3) camera-frame points with ``cell``-metre cells, the object's
    footprint grown by ``margin`` metres on every side."""
    origin, axes = table_frame(points, plane)
    local = (points - origin) @ axes
    u0, v0 = local[:, 0].min() - margin, local[:, 1].min() - margin
    shape = (
        int(np.ceil((local[:, 0].max() + margin - u0) / cell)),
        int(np.ceil((local[:, 1].max() + margin - v0) / cell)),
    )
    heights = np.zeros(shape)
    i = np.clip(((local[:, 0] - u0) / cell).astype(np.int64), 0, shape[0] - 1)
    j = np.clip(((local[:, 1] - v0) / cell).astype(np.int64), 0, shape[1] - 1)
    np.maximum.at(heights, (i, j), np.maximum(local[:, 2], 0.0))
    return HeightMap(heights, origin, axes, float(u0), float(v0), float(cell))


def footprint_axes(uv: np.ndarray) -> list[float]:
    """Angles (radians, in [0, pi)) of the minimum-area bounding rectangle's two sides of (N, 2)
    points (rotating calipers over the convex hull's edges); [] when degenerate."""
    try:
        hull = uv[ConvexHull(uv).vertices]
    except (QhullError, ValueError):
        return []
    edges = np.roll(hull, -1, axis=0) - hull
    angles = np.mod(np.arctan2(edges[:, 1], edges[:, 0]), np.pi / 2)
    best, best_area = 0.0, np.inf
    for angle in angles:
        c, s = np.cos(angle), np.sin(angle)
        turned = hull @ np.array([[c, -s], [s, c]])
        area = np.prod(turned.max(axis=0) - turned.min(axis=0))
        if area < best_area:
            best, best_area = float(angle), area
    return [best, best + np.pi / 2]


def grasp_angles(uv: np.ndarray, count: int) -> np.ndarray:
    """(A,) closing-axis angles in the table plane: ``count`` even ones in [0, pi) and the sides
    of the footprint's minimum-area rectangle (duplicates within 3 degrees dropped)."""
    angles: list[float] = []
    for angle in [*footprint_axes(uv), *np.arange(count) * np.pi / count]:
        angle = float(np.mod(angle, np.pi))
        if all(min(abs(angle - a), np.pi - abs(angle - a)) > np.radians(3) for a in angles):
            angles.append(angle)
    return np.array(angles)


def first_below(profile: np.ndarray, level: np.ndarray) -> np.ndarray:
    """(C,) index of the first of (C, T) samples at or below (C,) ``level``; T when none."""
    below = profile <= level[:, None]
    return np.where(below.any(axis=1), below.argmax(axis=1), profile.shape[1])


def haf_top_features(
    hmap: HeightMap, cells: np.ndarray, angles: np.ndarray, hand: HandModel
) -> dict[str, np.ndarray]:
    """HAF's idea on the grid, for every (cell, angle) pair (C = cells x angles rows).

    Along the closing axis through the cell (the pads' band: three lines, at its middle and its
    edges), the object run is the stretch around the cell that rises above the fingertips'
    level ``h_cell - finger_length`` (not below the table) on any line; the finger regions are
    the ``finger_thickness`` just beyond it on both sides. With the grip depth
    ``D = h_cell - level``: ``fill`` = mean over the run's samples (the centre region) of
    ``clip((h - level) / D, 0, 1)`` (1 when the hand's whole grip is object, less on a corner
    or an edge); ``clear`` = ``clip((h_cell - highest finger region) / D, 0, 1)`` (how far the
    fingers descend); ``haf = fill * clear``: HAF's height difference between the centre and
    the finger regions.

    Returns:
        'uv' (C, 2) the run's middle (table frame, metres), 'top' (C,) the cell's height,
        'direction' (C, 2) closing axis, 'haf' (C,) in [0, 1], 'fits' (C,) bool the run ends
        within the hand's opening on both sides.
    """
    step = hmap.cell / 2
    t = np.arange(0.0, hand.max_opening / 2 + hand.finger_thickness + hmap.cell + step, step)
    cell_uv = np.array([hmap.u0, hmap.v0]) + (cells + 0.5) * hmap.cell  # (N, 2)
    uv = np.repeat(cell_uv, len(angles), axis=0)
    c = np.tile(np.stack([np.cos(angles), np.sin(angles)], axis=1), (len(cells), 1))
    top = np.repeat(hmap.heights[cells[:, 0], cells[:, 1]], len(angles))
    level = np.maximum(top - hand.finger_length, 0.0) + hand.table_clearance
    depth = np.maximum(top - level, 1e-6)

    def profile(
        start: np.ndarray, axis: np.ndarray, offsets: np.ndarray, band: float
    ) -> np.ndarray:
        """(C, T, 3) heights at ``start + offsets * axis`` (C, 2) on 3 lines +-band across."""
        across = np.array([-band, 0.0, band])
        normal = np.stack([-axis[:, 1], axis[:, 0]], axis=1)
        where = (
            start[:, None, None, :]
            + offsets[None, :, None, None] * axis[:, None, None, :]
            + across[None, None, :, None] * normal[:, None, None, :]
        )  # (C, T, B, 2)
        return hmap.sample(where)

    right = profile(uv, c, t, hand.pad_half_width)
    left = profile(uv, c, -t, hand.pad_half_width)
    i_r = first_below(right.max(axis=2), level)
    i_l = first_below(left.max(axis=2), level)
    fits = (i_r < len(t)) & (i_l < len(t))
    t_r, t_l = t[np.minimum(i_r, len(t) - 1)], t[np.minimum(i_l, len(t) - 1)]
    finger_steps = max(round(hand.finger_thickness / step), 1)
    rows = np.arange(len(uv))[:, None]

    def finger_height(side: np.ndarray, first: np.ndarray) -> np.ndarray:
        window = np.minimum(first[:, None] + np.arange(finger_steps)[None, :], len(t) - 1)
        return side.max(axis=2)[rows, window].max(axis=1)

    fingers = np.maximum(finger_height(right, i_r), finger_height(left, i_l))
    clear = np.clip((top - fingers) / depth, 0.0, 1.0)
    index = np.arange(len(t))[None, :]
    in_run = np.concatenate([index < i_r[:, None], (index < i_l[:, None]) & (index > 0)], axis=1)
    samples = np.concatenate([right, left], axis=1).mean(axis=2)  # (C, 2T)
    fill_samples = np.clip((samples - level[:, None]) / depth[:, None], 0.0, 1.0)
    fill = (fill_samples * in_run).sum(axis=1) / np.maximum(in_run.sum(axis=1), 1)
    middle = uv + ((t_r - t_l) / 2)[:, None] * c
    haf = np.clip(fill * clear / HAF_SATURATION, 0.0, 1.0)
    return {"uv": middle, "top": top, "direction": c, "haf": haf, "fits": fits}


def top_cells(hmap: HeightMap, min_height: float, max_cells: int) -> np.ndarray:
    """(N, 2) cell indices of the height map's local maxima (3 x 3, plateaus included) higher
    than ``min_height``; at most ``max_cells``, evenly spread in raster order."""
    peaks = (maximum_filter(hmap.heights, size=3, mode="constant") <= hmap.heights) & (
        hmap.heights > min_height
    )
    cells = np.argwhere(peaks)
    if len(cells) > max_cells:
        cells = cells[np.linspace(0, len(cells) - 1, max_cells).round().astype(np.int64)]
    return cells


def top_candidates(
    clouds: tuple[np.ndarray, np.ndarray],
    hmap: HeightMap,
    plane: np.ndarray,
    hand: HandModel,
    angles: np.ndarray,
    min_height: float,
    max_cells: int,
) -> list[Candidate]:
    """Top grasps (approach straight down) at the height map's local maxima, palm face starting
    on the cell's top, scored as :func:`fitted_candidates` with q = HAF's
    :func:`haf_top_features`. Each cell keeps one closing angle (so a cluster's support counts
    cells, not angles): the highest HAF score, and among equal ones (saturated, the usual case)
    the narrowest fitted width, the parallel gripper's firmest squeeze. ``hand`` should be :func:`column_hand`'s."""
    cells = top_cells(hmap, min_height, max_cells)
    if len(cells) == 0:
        return []
    f = haf_top_features(hmap, cells, angles, hand)
    keep = f["fits"] & (f["haf"] > 0)
    if not keep.any():
        return []
    up = hmap.axes[:, 2]
    origins = hmap.to_camera(f["uv"][keep], f["top"][keep] - hand.reach)
    closings = f["direction"][keep] @ hmap.axes[:, :2].T
    poses = make_poses(origins, np.tile(-up, (len(origins), 1)), closings)
    haf = f["haf"][keep]
    fitted = fitted_candidates(clouds, poses, plane, hand, haf, "top")
    cell_of = np.flatnonzero(keep) // len(angles)
    best: dict[int, tuple[tuple[float, float], Candidate]] = {}
    for index, candidate in fitted:
        cell, rank = int(cell_of[index]), (float(haf[index]), -candidate.width)
        if cell not in best or rank > best[cell][0]:
            best[cell] = (rank, candidate)
    return [candidate for _, candidate in best.values()]


def front_candidates(
    clouds: tuple[np.ndarray, np.ndarray], hmap: HeightMap, plane: np.ndarray, hand: HandModel
) -> list[Candidate]:
    """Front grasps: approach horizontal along e1 (from the camera's side), closing along e2,
    at the object's mid height (raised where the palm would meet the table), one start every
    cell across the object; scored as :func:`fitted_candidates` with q = the fraction of the
    finger length, from the front surface on, where the height map reaches the grasp's height
    (the object's depth along the approach, which the camera does not see from the front).
    ``hand`` should be :func:`column_hand`'s."""
    local = (clouds[1] - hmap.origin) @ hmap.axes
    lowest = max(hand.pad_half_width, hand.palm_half_height) + hand.table_clearance + 1e-3
    height = max(local[:, 2].max() / 2, lowest)
    band = local[np.abs(local[:, 2] - height) <= hand.pad_half_width]
    if len(band) < hand.min_points:
        return []
    origins, fill = [], []
    along = np.arange(0.0, hand.finger_length, hmap.cell / 2)
    for v in np.arange(band[:, 1].min(), band[:, 1].max() + hmap.cell / 2, hmap.cell):
        front = band[np.abs(band[:, 1] - v) <= hand.max_opening / 2, 0].min()
        origins.append(hmap.origin + hmap.axes @ np.array([front + hand.reach, v, height]))
        column = hmap.sample(np.stack([front + along, np.full_like(along, v)], axis=1))
        fill.append(float(np.mean(column >= height)))
    n = len(origins)
    approach, closing = np.tile(hmap.axes[:, 0], (n, 1)), np.tile(hmap.axes[:, 1], (n, 1))
    poses = make_poses(np.array(origins), approach, closing)
    return [c for _, c in fitted_candidates(clouds, poses, plane, hand, np.array(fill), "front")]


def column_hand(hand: HandModel) -> HandModel:
    """``hand`` without the visible-grip check (``min_grip`` 0): a height map takes every
    column as filled from its top down to the table, so a box's unseen sides still count as
    grip; HAF's features (or the front fill) measure it from the grid instead."""
    return replace(hand, min_grip=0.0)


def centredness(fit: HandFit, hand: HandModel) -> np.ndarray:
    """(C,) in [0, 1]: how centred each fitted hand is along its pads' axis (y) on the object
    part between its fingers (any y): ``1 - |y_max + y_min| / (y_max - y_min)``."""
    half = np.nan_to_num(fit.widths, nan=0.0)[:, None] / 2
    x, y, z = fit.local[..., 0], fit.local[..., 1], fit.local[..., 2]
    held = (np.abs(x) <= half) & (z >= -hand.reach) & (z <= hand.tip)
    y_max = np.where(held, y, -np.inf).max(axis=1)
    y_min = np.where(held, y, np.inf).min(axis=1)
    found = held.any(axis=1)
    span = np.where(found, y_max, 0.0) - np.where(found, y_min, 0.0)
    offset = np.abs(np.where(found, y_max, 0.0) + np.where(found, y_min, 0.0))
    return np.where(span > 0, np.clip(1.0 - offset / np.maximum(span, 1e-9), 0.0, 1.0), 0.0)


def fitted_candidates(
    clouds: tuple[np.ndarray, np.ndarray],
    poses: np.ndarray,
    plane: np.ndarray,
    hand: HandModel,
    quality: np.ndarray,
    kind: str,
) -> list[tuple[int, Candidate]]:
    """Fit (C, 4, 4) poses to the (coarse (P, 3), fine (Q, 3)) ``clouds`` (:func:`fit_two_pass`)
    and score ``q * (0.5 + 0.25 centred + 0.25 room)``:
    q = ``quality`` (C,) in [0, 1]; centred = :func:`centredness`; room = ``1 - width / max_opening``. Returns (index into
    ``poses``, candidate) of the valid ones with a positive score."""
    out = []
    for index, fit in fit_two_pass(*clouds, poses, plane, hand):
        q = quality[index]
        room = 1.0 - np.nan_to_num(fit.widths, nan=hand.max_opening) / hand.max_opening
        score = q * (0.5 + 0.25 * centredness(fit, hand) + 0.25 * room)
        for k in np.flatnonzero(fit.valid & (score > 0)):
            candidate = Candidate(fit.poses[k], float(fit.widths[k]), float(score[k]), kind)
            out.append((int(index[k]), candidate))
    return out


def heightmap_grasps(
    points: np.ndarray,
    plane: np.ndarray,
    *,
    cell: float = 0.01,
    angles: int = 8,
    min_height: float = 0.01,
    max_cells: int = 150,
    front: bool = True,
    hand: HandModel = HAND,
    voxel: float = SEARCH_VOXEL_M,
    check_voxel: float = CHECK_VOXEL_M,
    cluster: bool = True,
) -> list[Candidate]:
    """HAF-like grasps (Fischinger et al.'s height accumulated features, as a fixed rule).

    A height map of the cloud over the table (:func:`height_map`, ``cell`` metres); top grasps
    (approach straight down, along -normal) at its local maxima, with closing axes at ``angles``
    even angles plus the footprint's minimum-area rectangle's sides, kept where the height falls
    below the fingertips' reach on both sides within the hand's opening and scored by the height
    difference between the centre region and the two finger regions (:func:`haf_top_features`);
    and, when ``front``, front grasps (:func:`front_candidates`). Every pose is then fitted to the
    cloud (:func:`fit_hand`). Deterministic: no randomness.

    Args:
        points: (N, 3) camera-frame object points, metres.
        plane: (4,) table plane, unit normal towards the camera.
        cell: height-map cell size, metres. angles: even closing angles in [0, 180) degrees.
        min_height: local maxima lower than this (metres) are ignored.
        max_cells: most local-maximum cells tried (evenly spread).
        front: also propose front grasps. hand: the hand.
        voxel, check_voxel: candidates are searched on the cloud thinned to ``voxel`` and
            re-fitted and checked on it thinned to ``check_voxel`` (metres).
        cluster: merge with :func:`dgcmjax.experience.clustering.cluster_grasps` (else raw candidates).

    Returns:
        candidates, best first.
    """
    points = np.asarray(points, dtype=np.float64)
    if len(points) < hand.min_points:
        return []
    hmap = height_map(points, plane, cell, hand.max_opening / 2 + hand.finger_thickness + 2 * cell)
    clouds = points[voxel_thin(points, voxel)], points[voxel_thin(points, check_voxel)]
    uv = ((points - hmap.origin) @ hmap.axes)[:, :2]
    columns = column_hand(hand)
    out = top_candidates(
        clouds, hmap, plane, columns, grasp_angles(uv, angles), min_height, max_cells
    )
    if front:
        out += front_candidates(clouds, hmap, plane, columns)
    return finish(out, cluster)
