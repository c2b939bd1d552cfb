"""The hand the two baselines fit (:class:`HandModel`), their candidates (:class:`Candidate`)
and the fit every candidate passes (:func:`fit_hand`, :func:`fit_two_pass`): the package
docstring describes both."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from dgcmjax.experience.clustering import cluster_grasps
from dgcmjax.experience.transfer import ClosingRegion, in_closing_region
from render.objects.grasps import FINGER_HALF_WIDTH, FINGER_PAD, FINGER_REACH, GRASP_MARGIN
from render.objects.grasps import MAX_GRASP_WIDTH as HAND_MAX_OPENING

SEARCH_VOXEL_M = 0.005  # the cloud candidates are searched on is thinned to this spacing ...
CHECK_VOXEL_M = 0.002  # ... and the survivors are re-fitted and checked on this one
CHUNK = 128  # candidates evaluated at once (memory: CHUNK x points x 3 floats)


@dataclass(frozen=True)
class HandModel:
    """The parallel-jaw hand (HSR-like), gripper frame, metres.

    Attributes:
        max_opening: largest fingertip distance (HSR: 0.135).
        margin: clearance added to the grasped extent (5 mm a finger).
        pad_half_width: half the finger pads' size along y (pads 2 cm wide).
        reach: the palm face lies this far behind the origin along -z.
        tip: the fingertips lie this far beyond the origin along z (fingers ``reach + tip`` long,
            within HSR's 0.049-0.094 m).
        finger_thickness: each finger's size along x.
        palm_half_height: half the palm's size along y.
        palm_depth: the palm's size along -z behind the palm face (for the table check).
        table_clearance: every corner of the hand stays this high above the table.
        surface_clearance: the palm face stays this far in front of the cloud.
        min_points: fewest cloud points between the fingers for a grasp.
        min_grip: the points between the fingers span at least this along the approach.
    """

    max_opening: float = HAND_MAX_OPENING
    margin: float = GRASP_MARGIN
    pad_half_width: float = FINGER_HALF_WIDTH
    reach: float = FINGER_REACH
    tip: float = FINGER_PAD
    finger_thickness: float = 0.01
    palm_half_height: float = 0.02
    palm_depth: float = 0.04
    table_clearance: float = 0.005
    surface_clearance: float = 0.003
    min_points: int = 5
    min_grip: float = 0.01

    @property
    def finger_length(self) -> float:
        """Palm face to fingertip along z, metres."""
        return self.reach + self.tip

    @property
    def palm_half_width(self) -> float:
        """Half the palm's size along x (it carries both fingers fully open)."""
        return self.max_opening / 2 + self.finger_thickness

    @property
    def region(self) -> ClosingRegion:
        """The space between the fingers, as :mod:`dgcmjax.experience.transfer` describes it."""
        return ClosingRegion(
            half_depth=self.pad_half_width, reach=self.reach, pad=self.tip, slack=0.0
        )

    def corners(self, widths: np.ndarray) -> np.ndarray:
        """(C, 24, 3) gripper-frame corners of both finger boxes (16) and the palm box (8) for
        (C,) openings in metres."""
        widths = np.asarray(widths, dtype=np.float64)
        half = widths[:, None] / 2
        xs = np.concatenate(
            [half, half + self.finger_thickness, -half, -half - self.finger_thickness], axis=1
        )
        ys = np.array([-1.0, 1.0]) * self.pad_half_width
        zs = np.array([-self.reach, self.tip])
        fingers = np.stack(
            np.broadcast_arrays(
                xs[:, :, None, None], ys[None, None, :, None], zs[None, None, None, :]
            ),
            axis=-1,
        ).reshape(len(widths), 16, 3)
        palm = np.array(
            [
                (sx * self.palm_half_width, sy * self.palm_half_height, z)
                for sx in (-1, 1)
                for sy in (-1, 1)
                for z in (-self.reach, -self.reach - self.palm_depth)
            ]
        )
        return np.concatenate([fingers, np.broadcast_to(palm, (len(widths), 8, 3))], axis=1)


HAND = HandModel()


@dataclass(frozen=True, eq=False)
class Candidate:
    """A baseline grasp.

    Attributes:
        T_cam_grasp: (4, 4) pose in the camera frame (gripper convention of docs/design.md section 2).
        width: opening in metres (the grasped extent + margin), at most the hand's.
        score: >= 0, larger is better (a cluster's: its members' sum).
        kind: how it was made: 'normal', 'top' or 'side' approach (antipodal), 'top' or
            'front' (height map).
        support: raw candidates merged into it (1 when unclustered).
    """

    T_cam_grasp: np.ndarray
    width: float
    score: float
    kind: str = ""
    support: int = 1


@dataclass
class HandFit:
    """What :func:`fit_hand` found for C candidate poses against P cloud points.

    Attributes:
        poses: (C, 4, 4) fitted camera-frame poses. widths: (C,) metres (NaN when nothing is
            between the fingers). valid: (C,) bool all checks passed.
        local: (C, P, 3) cloud points in each fitted gripper frame. between: (C, P) bool the
            points between the fingers. grip: (C,) their span along the approach, metres.
    """

    poses: np.ndarray
    widths: np.ndarray
    valid: np.ndarray
    local: np.ndarray
    between: np.ndarray
    grip: np.ndarray


def voxel_thin(points: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of one point (the first) per ``voxel``-metre cell of (N, 3) points, sorted."""
    keys = np.floor(points / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return np.sort(first)


def rotate_into(vectors: np.ndarray, rotations: np.ndarray) -> np.ndarray:
    """(C, P, 3) ``vectors @ R_c`` for (P, 3) vectors and (C, 3, 3) rotations: camera-frame
    directions in each of C frames (one matrix product)."""
    C, P = len(rotations), len(vectors)
    stacked = rotations.transpose(1, 0, 2).reshape(3, 3 * C)
    return np.ascontiguousarray((vectors @ stacked).reshape(P, C, 3).transpose(1, 0, 2))


def make_poses(origins: np.ndarray, approaches: np.ndarray, closings: np.ndarray) -> np.ndarray:
    """(C, 4, 4) poses: z = approach, x = closing (made orthogonal to z), y = z cross x."""
    z = approaches / np.linalg.norm(approaches, axis=1, keepdims=True)
    x = closings - z * np.sum(closings * z, axis=1, keepdims=True)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    poses = np.tile(np.eye(4), (len(origins), 1, 1))
    poses[:, :3, 0], poses[:, :3, 1], poses[:, :3, 2] = x, np.cross(z, x), z
    poses[:, :3, 3] = origins
    return poses


def corner_heights(
    poses: np.ndarray, widths: np.ndarray, plane: np.ndarray, hand: HandModel
) -> np.ndarray:
    """(C, 24) heights above the table of the hand's corners at (C, 4, 4) poses, (C,) widths."""
    corners = hand.corners(np.nan_to_num(widths, nan=hand.max_opening))
    world = np.einsum("cij,ckj->cki", poses[:, :3, :3], corners) + poses[:, None, :3, 3]
    return world @ plane[:3] + plane[3]


def _between_extent(
    local: np.ndarray, hand: HandModel
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Slab (C, P) bool of points in the pads' sweep (any x), window (C, P) bool of those within
    ``max_opening / 2`` of x = 0, and the window's (C,) x extremes (+-inf when empty)."""
    C, P, _ = local.shape
    slab = in_closing_region(local.reshape(-1, 3), np.inf, hand.region).reshape(C, P)
    window = slab & (np.abs(local[..., 0]) <= hand.max_opening / 2)
    lo = np.where(window, local[..., 0], np.inf).min(axis=1)
    hi = np.where(window, local[..., 0], -np.inf).max(axis=1)
    return slab, window, lo, hi


def midpoint(lo: np.ndarray, hi: np.ndarray, found: np.ndarray) -> np.ndarray:
    """(C,) ``(lo + hi) / 2`` where ``found``, else 0 (no inf - inf)."""
    return (np.where(found, lo, 0.0) + np.where(found, hi, 0.0)) / 2


def opening(lo: np.ndarray, hi: np.ndarray, found: np.ndarray, hand: HandModel) -> np.ndarray:
    """(C,) grasp width ``hi - lo + margin`` in metres where ``found``, else NaN."""
    return np.where(
        found, np.where(found, hi, 0.0) - np.where(found, lo, 0.0) + hand.margin, np.nan
    )


def _backoff(
    local: np.ndarray, poses: np.ndarray, widths: np.ndarray, plane: np.ndarray, hand: HandModel
) -> np.ndarray:
    """(C,) distance (metres, >= 0, inf when impossible) to back the hand off along -z so that
    the palm clears the cloud and every corner clears the table."""
    footprint = (np.abs(local[..., 0]) <= hand.palm_half_width) & (
        np.abs(local[..., 1]) <= hand.palm_half_height
    )
    nearest = np.where(footprint, local[..., 2], np.inf).min(axis=1)
    palm = np.maximum(0.0, -hand.reach + hand.surface_clearance - nearest)
    heights = corner_heights(poses, widths, plane, hand)
    deficit = np.maximum(0.0, hand.table_clearance - heights.min(axis=1))
    descent = -(poses[:, :3, 2] @ plane[:3])  # height lost per metre of approach
    with np.errstate(divide="ignore", invalid="ignore"):
        table = np.where(deficit <= 0, 0.0, np.where(descent > 1e-6, deficit / descent, np.inf))
    return np.maximum(palm, table)


def fit_hand(
    points: np.ndarray,
    poses: np.ndarray,
    plane: np.ndarray,
    hand: HandModel = HAND,
    rounds: int = 3,
) -> HandFit:
    """Slide back, re-centre and check C candidate poses against a cloud (module docstring).

    Args:
        points: (P, 3) camera-frame object points, metres.
        poses: (C, 4, 4) initial camera-frame poses (placed deep: palm face on the surface).
        plane: (4,) table plane. hand: the hand. rounds: slide/re-centre iterations.
    """
    poses = poses.copy()
    C = len(poses)
    blocked = np.zeros(C, dtype=bool)
    rotations = poses[:, :3, :3].astype(np.float32)
    local = rotate_into(points.astype(np.float32), rotations)  # (C, P, 3) float32: bandwidth
    local -= np.matmul(poses[:, None, :3, 3], poses[:, :3, :3]).astype(np.float32)
    # kept in step with the poses by move()

    def move(shift_x: np.ndarray, back: np.ndarray) -> None:
        """Origin += shift_x * x - back * z (gripper axes); the local points follow."""
        shift_x = np.where(np.isfinite(shift_x), shift_x, 0.0)
        back = np.where(np.isfinite(back), back, 0.0)
        poses[:, :3, 3] += shift_x[:, None] * poses[:, :3, 0] - back[:, None] * poses[:, :3, 2]
        local[..., 0] -= shift_x[:, None]
        local[..., 2] += back[:, None]

    for _ in range(rounds):
        _, _, lo, hi = _between_extent(local, hand)
        found = np.isfinite(lo)
        move(midpoint(lo, hi, found), np.zeros(C))
        back = _backoff(local, poses, opening(lo, hi, found, hand), plane, hand)
        blocked |= ~np.isfinite(back)
        move(np.zeros(C), back)

    slab, between, lo, hi = _between_extent(local, hand)
    found = np.isfinite(lo)
    move(midpoint(lo, hi, found), np.zeros(C))  # the same points, now centred on x = 0
    widths = opening(lo, hi, found, hand)
    sweep = np.nan_to_num(widths, nan=0.0)[:, None] / 2 + hand.finger_thickness
    in_fingers = slab & ~between & (np.abs(local[..., 0]) <= sweep)
    z_near = np.where(between, local[..., 2], np.inf).min(axis=1)
    z_far = np.where(between, local[..., 2], -np.inf).max(axis=1)
    grip = np.where(found, z_far - z_near, 0.0)
    valid = (
        found
        & ~blocked
        & (np.nan_to_num(widths, nan=np.inf) <= hand.max_opening + 1e-12)
        & ~in_fingers.any(axis=1)
        & (between.sum(axis=1) >= hand.min_points)
        & (grip >= hand.min_grip)
        & (_backoff(local, poses, widths, plane, hand) <= 1e-6)
    )
    return HandFit(poses, widths, valid, local, between, grip)


def fit_two_pass(
    coarse: np.ndarray,
    fine: np.ndarray,
    poses: np.ndarray,
    plane: np.ndarray,
    hand: HandModel,
    promising: Callable[[HandFit], np.ndarray] | None = None,
) -> Iterator[tuple[np.ndarray, HandFit]]:
    """Fit (C, 4, 4) poses on a ``coarse`` (P, 3) cloud, then re-fit the valid ones (and, with
    ``promising``, only those it marks True (C,) on their coarse fit) on the ``fine`` (Q, 3)
    cloud from where they ended (one slide/re-centre round) and check them there: widths and
    collisions are those of the fine cloud.

    Yields:
        (indices into ``poses`` (K,), the fine :class:`HandFit` of those K), in chunks.
    """
    survivors, fitted = [np.zeros(0, dtype=np.int64)], [np.zeros((0, 4, 4))]
    for start in range(0, len(poses), CHUNK):
        fit = fit_hand(coarse, poses[start : start + CHUNK], plane, hand)
        keep = fit.valid if promising is None else fit.valid & promising(fit)
        survivors.append(start + np.flatnonzero(keep))
        fitted.append(fit.poses[keep])
    index, refit = np.concatenate(survivors), np.concatenate(fitted)
    for start in range(0, len(index), CHUNK):
        part = slice(start, start + CHUNK)
        yield index[part], fit_hand(fine, refit[part], plane, hand, rounds=1)


def finish(candidates: list[Candidate], cluster: bool) -> list[Candidate]:
    """Sort by score (best first) and, when ``cluster``, merge with
    :func:`dgcmjax.experience.clustering.cluster_grasps` (module docstring): one candidate a cluster, with
    its best member's pose and width and the members' summed score, best cluster first."""
    candidates = sorted(candidates, key=lambda c: -c.score)
    if not cluster or not candidates:
        return candidates
    clusters = cluster_grasps(
        [c.T_cam_grasp for c in candidates],
        [c.width for c in candidates],
        [c.score for c in candidates],
    )
    merged = []
    for group in clusters:
        best = candidates[group.members[0]]
        merged.append(
            Candidate(best.T_cam_grasp, best.width, group.score, best.kind, len(group.members))
        )
    return merged


def perpendicular(v: np.ndarray, a: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Unit component of ``v`` (3,) orthogonal to unit ``a`` (3,); ``fallback``'s when ``v`` is
    nearly parallel to ``a``; any perpendicular when both are."""
    for w in (v, fallback, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])):
        r = w - (w @ a) * a
        if np.linalg.norm(r) > 0.3 * np.linalg.norm(w):
            return r / np.linalg.norm(r)
    raise AssertionError("unreachable: two basis vectors cannot both be parallel to a")
