"""The GPD-like antipodal baseline (:func:`antipodal_grasps`) and the geometric quality it
scores a pose with (:func:`pose_quality`, which the fusion also uses)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

from robot.baselines.hand import (
    CHECK_VOXEL_M,
    HAND,
    SEARCH_VOXEL_M,
    Candidate,
    HandFit,
    HandModel,
    finish,
    fit_hand,
    fit_two_pass,
    make_poses,
    perpendicular,
    rotate_into,
    voxel_thin,
)

FRICTION_CONE_DEG = 25.0  # contact normals within this angle of the closing axis are antipodal
CONTACT_TOLERANCE_M = 0.004  # points this close to a pad's extreme are its contacts


def darboux_axes(
    points: np.ndarray, normals: np.ndarray, samples: np.ndarray, neighbours: int = 20
) -> tuple[np.ndarray, np.ndarray]:
    """(S, 3) unit normals and (S, 3) curvature axes at sampled points (GPD's local frame).

    The curvature axis is the direction along which the neighbours' normals vary least: the
    eigenvector of the smallest eigenvalue of their scatter ``sum n n^T`` (a cylinder's axis).
    """
    k = min(neighbours, len(points))
    _, index = cKDTree(points).query(points[samples], k=k)
    index = index.reshape(len(samples), k)
    near = normals[index]  # (S, k, 3)
    scatter = np.einsum("ski,skj->sij", near, near)
    _, vectors = np.linalg.eigh(scatter)
    normal = normals[samples] / np.linalg.norm(normals[samples], axis=1, keepdims=True)
    return normal, vectors[:, :, 0]


def antipodal_orientations(
    normal: np.ndarray, axis: np.ndarray, up: np.ndarray, angles_deg: Sequence[float]
) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """[(kind, approach (3,), closing (3,))] candidate hand orientations at one surface point.

    Approaches: against the normal ('normal'), straight down ('top') and horizontally against
    the normal's horizontal part ('side'); near-duplicates (within 10 degrees) and approaches
    from below the table are dropped. Closing axes: the binormal ``normal x axis`` (around a
    cylinder) projected orthogonal to the approach, turned about the approach by ``angles_deg``.
    """
    approaches = [("normal", -normal), ("top", -up)]
    horizontal = normal - (normal @ up) * up
    if np.linalg.norm(horizontal) > 0.3:
        approaches.append(("side", -horizontal / np.linalg.norm(horizontal)))
    kept: list[tuple[str, np.ndarray]] = []
    for kind, a in approaches:
        if a @ up > 0.2 or any(a @ b > np.cos(np.radians(10)) for _, b in kept):
            continue
        kept.append((kind, a))
    out = []
    for kind, a in kept:
        reference = perpendicular(np.cross(normal, axis), a, axis)
        other = np.cross(a, reference)
        for angle in np.radians(np.asarray(angles_deg, dtype=np.float64)):
            out.append((kind, a, np.cos(angle) * reference + np.sin(angle) * other))
    return out


def antipodal_quality(
    fit: HandFit, normals: np.ndarray, friction_cone_deg: float, tolerance: float
) -> np.ndarray:
    """(C,) in [0, 1]: mean over the two fingers of the fraction of their contacts (points between
    the fingers within ``tolerance`` of that pad's extreme) whose (P, 3) normal lies within the
    friction cone of the closing axis, facing that finger."""
    local_normals = rotate_into(normals, fit.poses[:, :3, :3])
    x = fit.local[..., 0]
    hi = np.where(fit.between, x, -np.inf).max(axis=1, keepdims=True)
    lo = np.where(fit.between, x, np.inf).min(axis=1, keepdims=True)
    cos_cone = np.cos(np.radians(friction_cone_deg))
    quality = np.zeros(len(x))
    for side, extreme in ((1.0, hi), (-1.0, lo)):
        contact = fit.between & (np.abs(x - extreme) <= tolerance)
        good = contact & (side * local_normals[..., 0] >= cos_cone)
        quality += good.sum(axis=1) / np.maximum(contact.sum(axis=1), 1) / 2
    return quality


def hand_score(fit: HandFit, antipodality: np.ndarray, hand: HandModel = HAND) -> np.ndarray:
    """(C,) the antipodal baseline's score of fitted hands: ``a * (0.5 + 0.25 g + 0.25 f)``, with
    ``antipodality`` a (C,) from :func:`antipodal_quality`, g the fraction of the finger length the
    object fills, f = ``1 - width / max_opening`` (room in the hand). In [0, 1]."""
    fill = np.clip(fit.grip / hand.finger_length, 0.0, 1.0)
    room = 1.0 - np.nan_to_num(fit.widths, nan=hand.max_opening) / hand.max_opening
    return antipodality * (0.5 + 0.25 * fill + 0.25 * room)


def pose_quality(
    points: np.ndarray,
    normals: np.ndarray,
    plane: np.ndarray,
    poses: np.ndarray,
    *,
    friction_cone_deg: float = FRICTION_CONE_DEG,
    hand: HandModel = HAND,
    check_voxel: float = CHECK_VOXEL_M,
) -> tuple[np.ndarray, HandFit]:
    """The antipodal baseline's score of given grasp poses, wherever they came from.

    Each (4, 4) camera-frame pose is fitted as the baseline re-fits its survivors (one
    slide-back / re-centre round of :func:`fit_hand` on the cloud thinned to ``check_voxel``) and
    scored by :func:`hand_score`; a fit failing the hand's checks scores 0. A pose the baseline
    itself returned scores what the baseline gave it (the fit of a fitted pose moves it by float32
    rounding only).

    Args:
        points: (N, 3) camera-frame object points, metres. normals: (N, 3) their unit normals.
        plane: (4,) table plane. poses: (C, 4, 4) camera-frame grasp poses.

    Returns:
        ((C,) scores in [0, 1], the :class:`HandFit` of the poses, its ``poses`` the fitted ones).
    """
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    fine = voxel_thin(points, check_voxel)
    fit = fit_hand(points[fine], poses, plane, hand, rounds=1)
    if len(poses) == 0 or len(fine) == 0:
        return np.zeros(len(poses)), fit
    quality = antipodal_quality(fit, normals[fine], friction_cone_deg, CONTACT_TOLERANCE_M)
    return np.where(fit.valid, hand_score(fit, quality, hand), 0.0), fit


def antipodal_grasps(
    points: np.ndarray,
    normals: np.ndarray,
    plane: np.ndarray,
    *,
    rng: np.random.Generator,
    samples: int = 120,
    angles_deg: Sequence[float] = (0.0, 45.0, 90.0, 135.0),
    friction_cone_deg: float = FRICTION_CONE_DEG,
    hand: HandModel = HAND,
    voxel: float = SEARCH_VOXEL_M,
    check_voxel: float = CHECK_VOXEL_M,
    cluster: bool = True,
) -> list[Candidate]:
    """GPD-like antipodal grasps on a segmented object (module docstring for the hand checks).

    ``samples`` surface points are drawn with ``rng``; at each, hand orientations come from the
    local frame (:func:`antipodal_orientations`), the hand is fitted (:func:`fit_hand`) and
    scored ``a * (0.5 + 0.25 g + 0.25 f)``: a = antipodality (:func:`antipodal_quality`), g = the
    fraction of the finger length the object fills, f = ``1 - width / max_opening`` (room in the
    hand). Candidates with score 0 (no antipodal contact) are dropped; so are those with none on
    the coarse cloud, before the dense re-check (:func:`fit_two_pass`).

    Args:
        points: (N, 3) camera-frame object points, metres.
        normals: (N, 3) their unit outward normals (camera frame; e.g. facing the camera).
        plane: (4,) table plane, unit normal towards the camera.
        rng: the only source of randomness (which points are sampled).
        samples: surface points sampled. angles_deg: closing axes about each approach.
        friction_cone_deg: half-angle of the friction cone. hand: the hand.
        voxel, check_voxel: candidates are searched on the cloud thinned to ``voxel`` and
            re-fitted and checked on it thinned to ``check_voxel`` (metres).
        cluster: merge with :func:`dgcmjax.experience.clustering.cluster_grasps` (else raw candidates).

    Returns:
        candidates, best first.
    """
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    if len(points) < hand.min_points:
        return []
    coarse = voxel_thin(points, voxel)
    fine = voxel_thin(points, check_voxel)
    cloud, cloud_normals = points[coarse], normals[coarse]
    chosen = np.sort(rng.choice(len(cloud), size=min(samples, len(cloud)), replace=False))
    normal, axis = darboux_axes(cloud, cloud_normals, chosen)
    up = plane[:3]
    kinds, origins, approaches, closings = [], [], [], []
    for s, p in enumerate(cloud[chosen]):
        for kind, a, x in antipodal_orientations(normal[s], axis[s], up, angles_deg):
            kinds.append(kind)
            origins.append(p + hand.reach * a)
            approaches.append(a)
            closings.append(x)
    if not kinds:
        return []
    poses = make_poses(np.array(origins), np.array(approaches), np.array(closings))

    def antipodal(fit: HandFit, normals: np.ndarray = cloud_normals) -> np.ndarray:
        return antipodal_quality(fit, normals, friction_cone_deg, CONTACT_TOLERANCE_M)

    out = []
    for index, fit in fit_two_pass(
        cloud, points[fine], poses, plane, hand, lambda fit: antipodal(fit) > 0
    ):
        score = hand_score(fit, antipodal(fit, normals[fine]), hand)
        for k in np.flatnonzero(fit.valid & (score > 0)):
            kind = kinds[index[k]]
            out.append(Candidate(fit.poses[k], float(fit.widths[k]), float(score[k]), kind))
    return finish(out, cluster)
