"""Two geometric grasp baselines on a segmented object: GPD-like antipodal and HAF-like height map.

Both work on the object's camera-frame points (N, 3) (metres, OpenCV frame) and the table plane
``(a, b, c, d)`` of :mod:`robot.segmentation` (unit normal towards the camera, so
``n . p + d`` is a point's height above the table). They return :class:`Candidate` grasps in the
gripper convention of docs/design.md section 2 (origin between the fingertips, z = approach, x =
closing, y = z cross x), sorted by score, best first, merged by default with
:func:`dgcmjax.experience.clustering.cluster_grasps` (5 cm / 15 degrees): clusters are ranked by their
members' summed score, as the paper ranks clusters, and each is represented by its best member's
pose and width (``support`` counts the members). Not the members' mean pose: a mean of grasps
fitted at different places is a grasp nobody checked against the cloud and the table, and it
drifts towards wherever more samples fell. ``cluster=False`` returns the raw candidates.

The hand (:class:`HandModel`, defined once here; :class:`dgcmjax.experience.transfer.ClosingRegion` is
reused for the space between the fingers, with these dimensions): two finger boxes, each
``finger_thickness`` (1 cm) along x and ``2 * pad_half_width`` (2 cm) along y, from the palm face
at ``z = -reach`` (5 cm behind the origin) to the fingertips at ``z = +tip`` (1 cm beyond it):
6 cm fingers, within HSR's 0.049-0.094 m, and the same finger sweep as the repository's grasp
annotations (``render.objects.grasps``), so the origin sits between the pads 1 cm short of the
tips, as there; inner pad faces at ``x = +-width / 2``; a palm box
``max_opening + 2 * finger_thickness`` wide behind the palm face. Every candidate passes
:func:`fit_hand`:

- slide back: starting deep (palm face on the sampled surface point), the hand backs off along
  its approach until no cloud point lies behind the palm face within the palm's cross-section
  (the palm and the wrist behind it) and every corner of the fingers and the palm is at least
  ``table_clearance`` above the table (no back-off helps a hand that does not descend: such a
  pose is rejected);
- re-centre: the origin moves along the closing axis to the middle of the cloud points between
  the fingers (within ``max_opening / 2`` of the previous centre); width = their extent +
  ``margin`` (1 cm);
- reject when wider than ``max_opening``, when a cloud point lies inside a finger box, when
  fewer than ``min_points`` points lie between the fingers, or when they span less than
  ``min_grip`` along the approach.

Candidates are searched on the cloud thinned to 5 mm and the survivors re-fitted and checked on
it thinned to 2 mm (:func:`fit_two_pass`), so widths and collisions are those of the dense cloud.
Unseen space (behind the object, table shadows) counts as free: these are single-view baselines.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace

import numpy as np
from scipy.ndimage import maximum_filter
from scipy.spatial import ConvexHull, QhullError, cKDTree

from dgcmjax.experience.clustering import cluster_grasps
from dgcmjax.experience.transfer import ClosingRegion, in_closing_region
from render.objects.grasps import FINGER_HALF_WIDTH, FINGER_PAD, FINGER_REACH, GRASP_MARGIN
from render.objects.grasps import MAX_GRASP_WIDTH as HAND_MAX_OPENING
from robot.segmentation import height_above

FRICTION_CONE_DEG = 25.0  # contact normals within this angle of the closing axis are antipodal
CONTACT_TOLERANCE_M = 0.004  # points this close to a pad's extreme are its contacts
SEARCH_VOXEL_M = 0.005  # the cloud candidates are searched on is thinned to this spacing ...
CHECK_VOXEL_M = 0.002  # ... and the survivors are re-fitted and checked on this one
CHUNK = 128  # candidates evaluated at once (memory: CHUNK x points x 3 floats)
HAF_SATURATION = 0.5  # HAF features at or above this count fully (the 1 cm grid aliases above)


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


# --------------------------------------------------------------------------------------------
# GPD-like antipodal baseline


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


def perpendicular(v: np.ndarray, a: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Unit component of ``v`` (3,) orthogonal to unit ``a`` (3,); ``fallback``'s when ``v`` is
    nearly parallel to ``a``; any perpendicular when both are."""
    for w in (v, fallback, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])):
        r = w - (w @ a) * a
        if np.linalg.norm(r) > 0.3 * np.linalg.norm(w):
            return r / np.linalg.norm(r)
    raise AssertionError("unreachable: two basis vectors cannot both be parallel to a")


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


# --------------------------------------------------------------------------------------------
# HAF-like height-map baseline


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
