"""Grasp transfer (paper section "Generating Grasp Proposals"): an experience's grasp onto a new view.

For an input crop i, an experience e and the decoder's V_{i;e} (i's pixels in e's VD-NOC):

1. ROI of e: its object points inside the gripper's closing region at its grasp
   (:func:`roi_mask`). ROI of i: the pixels whose V_{i;e} lies within ``theta_c`` (VD-NOC units)
   of e's ROI VD-NOC values (nearest neighbour).
2. Rotation: each pixel of i gives its 3D point in i's camera and, through e's VD-NOC
   normalisation, the 3D point of e it corresponds to (metres); the rotation is the SVD
   (Kabsch) solution on these correspondences, refitted without the worst 20 %. Two choices
   differ from the paper (docs/design.md section 4; accuracy in docs/results.md): the SVD runs
   on metres, each side de-normalised with its own view's eq. 1 (on the normalised values it is
   not a rotation when the views' extents differ), and on all the object's correspondences
   rather than the ROI's (a top grasp's ROI is a thin strip whose orientation noisy predictions
   fix poorly), the ROI's carrying half the weight (a handle's few pixels fix a mug's turn
   about its axis, which its body leaves free). ``TransferSettings(rotation_region='roi')``
   restores the paper's.
3. Translation: the difference of the mid-range centres ((max + min) / 2, as eq. 1) of the two
   corresponding ROI point sets, in metres, after the rotation.
4. Rotation refinement (not in the paper; ``object_icp``): ICP (point-to-point, Open3D's
   algorithm on one k-d tree of i's points that all of a query's transfers share:
   :mod:`dgcmjax.experience.icp`) of e's whole object points onto i's, from that start moved to
   the position step 5 finds; its rotation is kept and step 3 redone with it. Correspondences fix the side of a mug's handle
   only loosely (a median 25 degrees off on the semantic queries), the shape well (6).
5. ICP of e's ROI points onto i's object points, from that start. On a rim or a cylinder the
   ROI slides freely about the symmetry axis and ICP then turns the grasp, so by default only
   the position ICP finds is kept (``icp_mode='translation'``; ``'full'`` is the paper's).
6. Stand-off: the grasp moves along its approach so that the first input surface inside its
   closing footprint lies as far from the origin as e's did (e's finger depth is kept).
7. Score ``exp(-||f_i - f_e||)`` (the paper's) times the transfer's agreement (not in the
   paper; ``agreement_distance``): the fraction of e's object points that the transform lays
   within 5 mm of i's surface. A handle grasp carried to a mug's far side moves e's handle
   where i has none (on the semantic queries a median 0.07 of the points agree for wrong
   transfers, 0.41 for right ones); width: e's, widened until both fingers land in free space
   (:func:`opening_width`: a ring's wall pinch stays a pinch), rejected above the gripper's
   opening.

Frames: camera frame (OpenCV), metres; poses (4, 4) ``T_cam_grasp``; gripper frame as docs/design.md
section 2 (z approach, x closing).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from dgcmjax.experience.icp import PointTree
from render.camera import backproject
from render.gripper import GRASP_MARGIN, MAX_GRASP_WIDTH
from render.preprocess import from_vdnoc

THETA_C = 0.3  # ROI correspondence threshold in VD-NOC units (paper)
MIN_ROI_POINTS = 12  # fewer correspondences than this is no transfer


@dataclass(frozen=True)
class ClosingRegion:
    """The space between the fingers, in the gripper frame (metres).

    ``|x| <= width / 2 + slack`` (closing axis), ``|y| <= half_depth`` (across the pads) and
    ``-reach <= z <= pad`` (along the approach: from the palm side of the fingers to their tips).
    ``finger`` is a finger's thickness along x (the opening must leave it free space).
    """

    half_depth: float = 0.02
    reach: float = 0.05
    pad: float = 0.01
    slack: float = 0.005
    finger: float = 0.008  # a finger's thickness along the closing axis


REGION = ClosingRegion()


def in_gripper(points: np.ndarray, T_cam_grasp: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points -> (N, 3) gripper-frame points."""
    return (points - T_cam_grasp[:3, 3]) @ T_cam_grasp[:3, :3]


def in_closing_region(
    local: np.ndarray, width: float, region: ClosingRegion = REGION
) -> np.ndarray:
    """(N,) bool: gripper-frame points (N, 3) between the fingers of a grasp of ``width``."""
    return (
        (np.abs(local[:, 0]) <= width / 2 + region.slack)
        & (np.abs(local[:, 1]) <= region.half_depth)
        & (local[:, 2] >= -region.reach)
        & (local[:, 2] <= region.pad)
    )


def roi_mask(
    points: np.ndarray,
    mask: np.ndarray,
    T_cam_grasp: np.ndarray,
    width: float,
    region: ClosingRegion = REGION,
) -> np.ndarray:
    """(S, S) bool ROI of a view: object pixels whose points (S, S, 3) lie in the closing region."""
    roi = np.zeros(mask.shape, dtype=bool)
    roi[mask] = in_closing_region(in_gripper(points[mask], T_cam_grasp), width, region)
    return roi


def opening_width(
    local: np.ndarray, min_width: float, margin: float, region: ClosingRegion = REGION
) -> float:
    """The narrowest opening, at least ``min_width``, whose two fingers land in free space.

    A finger opened to ``w`` sweeps ``w / 2 <= |x| <= w / 2 + finger`` of the closing region;
    while object points (``local``: (N, 3) gripper-frame, those already inside the closing
    region) lie in that slab, the opening grows to clear them by ``margin / 2`` a side. So a
    pinch of a ring's wall opens around the wall only (the fingers fit into the hole) rather than
    spanning the ring, and a solid body's opening covers its whole extent plus ``margin``.
    Returns metres (possibly above the gripper's opening: the caller rejects).

    Raises:
        ValueError: ``margin`` is not positive (the opening would stop growing on a point).
    """
    if margin <= 0:
        raise ValueError(f"margin must be positive (metres), got {margin}")
    x = np.abs(local[:, 0])
    half = min_width / 2
    while True:
        blocking = x[(x >= half) & (x <= half + region.finger)]
        if not len(blocking):
            return 2 * half
        half = float(blocking.max()) + margin / 2


def surface_offset(
    points: np.ndarray, T_cam_grasp: np.ndarray, width: float, region: ClosingRegion = REGION
) -> float | None:
    """Gripper-frame z of the first surface point (N, 3 camera-frame) in the grasp's footprint
    (the closing region's x-y band, any z), or None when the footprint is empty."""
    local = in_gripper(points, T_cam_grasp)
    band = (np.abs(local[:, 0]) <= width / 2 + region.slack) & (
        np.abs(local[:, 1]) <= region.half_depth
    )
    return float(local[band, 2].min()) if band.any() else None


def view_points(depth: np.ndarray, mask: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 3) float64 camera-frame points of a crop's masked pixels with depth (metres)."""
    keep = mask & (depth > 0)
    return backproject(np.where(keep, depth, 0), K)[keep]


def kabsch(source: np.ndarray, target: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """(3, 3) rotation R minimising ``sum w ||R (s - s̄) - (t - t̄)||²`` over (N, 3) pairs, with
    (N,) non-negative ``weights`` (all equal when None) and s̄, t̄ the weighted means."""
    if weights is None:
        s, t = source - source.mean(axis=0), target - target.mean(axis=0)
        H = s.T @ t
    else:
        w = np.asarray(weights, np.float64) / np.sum(weights)
        s, t = source - w @ source, target - w @ target
        H = (s * w[:, None]).T @ t
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    return Vt.T @ np.diag([1.0, 1.0, d]) @ U.T


def trimmed_kabsch(
    source: np.ndarray,
    target: np.ndarray,
    trim: float,
    rounds: int = 3,
    weights: np.ndarray | None = None,
) -> np.ndarray:
    """:func:`kabsch` refitted ``rounds`` times on the pairs whose residual is below the
    ``1 - trim`` quantile (robust to a fraction ``trim`` of wrong correspondences); (N,)
    ``weights`` as there."""
    keep = np.ones(len(source), dtype=bool)
    R = kabsch(source, target, weights)
    for _ in range(rounds if trim > 0 else 0):
        if weights is None:
            s_mean, t_mean = source[keep].mean(axis=0), target[keep].mean(axis=0)
        else:
            w = weights * keep / np.sum(weights * keep)
            s_mean, t_mean = w @ source, w @ target
        residual = np.linalg.norm((source - s_mean) @ R.T - (target - t_mean), axis=1)
        keep = residual <= np.quantile(residual, 1 - trim)
        R = kabsch(source[keep], target[keep], None if weights is None else weights[keep])
    return R


def roi_weights(matched: np.ndarray, share: float | None) -> np.ndarray | None:
    """(N,) weights giving the (N,) bool ``matched`` correspondences ``share`` of the total and
    the others the rest, each group's equally; None (all equal) when ``share`` is None or one
    group is empty."""
    m = int(matched.sum())
    if share is None or m in (0, len(matched)):
        return None
    return np.where(matched, share / m, (1.0 - share) / (len(matched) - m))


def midrange(points: np.ndarray) -> np.ndarray:
    """(3,) ``(max + min) / 2`` per axis of (N, 3) points (eq. 1's centre)."""
    return (points.max(axis=0) + points.min(axis=0)) / 2


def rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


@dataclass
class GraspProposal:
    """A grasp for the input view.

    Attributes:
        T_cam_grasp: (4, 4) pose in the input's camera frame. width: opening in metres.
        score: exp(-||f_i - f_e||) times ``agreement``, in [0, 1]. distance: ||f_i - f_e||.
        experience_id: the database row it came from (None when unknown).
        roi_input: (S, S) bool input pixels matched to the experience's ROI.
        icp_fitness: fraction of the experience's ROI points ICP matched.
        agreement: fraction of the experience's object points the transform lays on the
            input's surface (1 when the settings leave it out).
    """

    T_cam_grasp: np.ndarray
    width: float
    score: float
    distance: float = 0.0
    experience_id: int | None = None
    roi_input: np.ndarray | None = field(default=None, repr=False)
    icp_fitness: float = 0.0
    agreement: float = 1.0


@dataclass(frozen=True)
class TransferFailure:
    """Why an experience gave no grasp (``reason``: 'no-roi', 'too-wide', 'no-surface',
    'disagrees': none of its object points lands on the input's surface, or 'too-far': the
    transferred grasp lies beyond a depth camera's range, set by the proposer)."""

    reason: str
    experience_id: int | None = None


@dataclass(frozen=True)
class TransferSettings:
    """How grasps are carried over (defaults measured with ``python -m
    dgcmjax.commands.transfer_accuracy`` and ``evaluate.py semantic``; docs/results.md).

    Attributes:
        theta_c: ROI correspondence threshold, VD-NOC units (paper: 0.3).
        rotation_region: 'object' fits the rotation on all the input's correspondences,
            'roi' on the ROI's only (the paper).
        roi_share: with 'object', the share of the rotation fit's weight that the ROI's
            correspondences carry (the rest share the remainder); None weighs every
            correspondence the same. A handle is a few per cent of a mug's pixels, and the
            body, a surface of revolution, leaves the turn about its axis to them.
        trim: fraction of worst correspondences dropped while fitting the rotation (refitted
            three times).
        object_icp: refine the rotation by ICP of the experience's whole object onto the
            input's, from the correspondences' fit at the position the ROI's ICP finds, and
            keep ICP's rotation (the object's shape fixes what loose correspondences leave
            free: a mug's turn about its axis).
        icp_mode: 'translation' keeps the correspondences' rotation and takes the position ICP
            finds for the experience's ROI; 'full' takes ICP's whole transform (the paper);
            'none' skips ICP.
        icp_distance: ICP's correspondence distance, metres.
        agreement_distance: an experience point the transform lays within this distance of
            the input's surface agrees (metres; about twice the sensor's axial noise at 1 m);
            the score is ``exp(-||f_i - f_e||)`` times the agreeing fraction. None leaves the
            paper's score.
        region: the gripper's closing region. max_width: the gripper's opening, metres.
    """

    theta_c: float = THETA_C
    rotation_region: str = "object"
    roi_share: float | None = 0.5
    trim: float = 0.2
    object_icp: bool = True
    icp_mode: str = "translation"
    icp_distance: float = 0.01
    agreement_distance: float | None = 0.005
    region: ClosingRegion = REGION
    max_width: float = MAX_GRASP_WIDTH

    def __post_init__(self) -> None:
        if self.rotation_region not in ("object", "roi"):
            raise ValueError(
                f"rotation_region must be 'object' or 'roi', got {self.rotation_region!r}"
            )
        if self.roi_share is not None and not 0.0 <= self.roi_share <= 1.0:
            raise ValueError(f"roi_share must lie in [0, 1] or be None, got {self.roi_share}")
        if self.agreement_distance is not None and not self.agreement_distance > 0:
            raise ValueError(
                f"agreement_distance must be positive (metres) or None, got "
                f"{self.agreement_distance}"
            )
        if self.icp_mode not in ("translation", "full", "none"):
            raise ValueError(
                f"icp_mode must be 'translation', 'full' or 'none', got {self.icp_mode!r}"
            )


DEFAULT_SETTINGS = TransferSettings()


def surface_agreement(
    source: np.ndarray, target: np.ndarray | PointTree, T: np.ndarray, distance: float
) -> float:
    """Fraction of (N, 3) ``source`` points that the (4, 4) ``T`` puts strictly within
    ``distance`` (metres) of the nearest ``target`` point ((M, 3), or their :class:`PointTree`)."""
    tree = target if isinstance(target, PointTree) else PointTree(target)
    moved = source @ T[:3, :3].T + T[:3, 3]
    return float(np.mean(tree.nearest(moved, distance)[0] >= 0))


def fitted_width(
    object_points: np.ndarray,
    T_cam_grasp: np.ndarray,
    min_width: float,
    settings: TransferSettings,
) -> float:
    """:func:`opening_width` of a grasp on an input's (N, 3) camera-frame object points (metres),
    counting the points inside the closing region of the gripper's full opening."""
    local = in_gripper(object_points, T_cam_grasp)
    between = in_closing_region(local, settings.max_width, settings.region)
    return opening_width(local[between], min_width, GRASP_MARGIN, settings.region)


def align_experience(
    object_points: np.ndarray,
    values: np.ndarray,
    matched: np.ndarray,
    experience,
    experience_points: np.ndarray,
    settings: TransferSettings,
    tree: PointTree | None = None,
) -> tuple[np.ndarray, float]:
    """(4, 4) ``T_input_experience`` and the ROI ICP's fitness (steps 2-5 of the module
    docstring).

    Args:
        object_points: (N, 3) the input's object points (metres, camera frame).
        values: (N, 3) V_{i;e} of those points. matched: (N,) bool the input's ROI.
        experience_points: (M, 3) the experience's object points (metres, its camera frame):
            :func:`view_points` of its depth crop and mask.
        tree: the :class:`PointTree` of ``object_points`` (built here when None).
    """
    tree = PointTree(object_points) if tree is None else tree
    e = experience
    corresponding = from_vdnoc(values, e.vdnoc_center, e.vdnoc_extent)  # (N, 3) in e, metres
    if settings.rotation_region == "object":
        weights = roi_weights(matched, settings.roi_share)
        R = trimmed_kabsch(corresponding, object_points, settings.trim, weights=weights)
    else:
        R = trimmed_kabsch(corresponding[matched], object_points[matched], settings.trim)

    roi = experience_points[e.roi[e.mask & (e.depth_crop > 0)]]  # view_points of the ROI
    centre = np.append(roi.mean(axis=0), 1.0)

    def placed(R: np.ndarray) -> np.ndarray:  # step 3: the ROIs' mid-range centres together
        t = midrange(object_points[matched]) - midrange(corresponding[matched] @ R.T)
        return rigid(R, t)

    def roi_icp(T: np.ndarray) -> tuple[np.ndarray, float]:  # step 5, 'translation' mode
        refined, fitness = tree.icp(roi, T, settings.icp_distance)
        moved = T.copy()
        moved[:3, 3] += (refined @ centre - T @ centre)[:3]
        return moved, fitness

    T = placed(R)
    if settings.object_icp:  # step 4, from the position the ROI's ICP finds
        start = roi_icp(T)[0]
        T = placed(tree.icp(experience_points, start, settings.icp_distance)[0][:3, :3])
    if settings.icp_mode == "none":
        return T, 0.0
    if settings.icp_mode == "full":
        return tree.icp(roi, T, settings.icp_distance)
    return roi_icp(T)


def transfer_grasp(
    input_points: np.ndarray,
    input_mask: np.ndarray,
    predicted_vdnoc: np.ndarray,
    experience,
    distance: float,
    settings: TransferSettings = DEFAULT_SETTINGS,
    tree: PointTree | None = None,
) -> GraspProposal | TransferFailure:
    """Carry ``experience``'s grasp onto the input view (module docstring, steps 1-7).

    Args:
        input_points: (S, S, 3) camera-frame points of the input crop (metres), 0 off the mask.
        input_mask: (S, S) bool object pixels of the input crop.
        predicted_vdnoc: (S, S, 3) V_{i;e} from the decoder (or the true one, for an oracle).
        experience: a :class:`dgcmjax.experience.record.Experience`.
        distance: ||f_i - f_e|| (the score is ``exp(-distance)`` times the agreement).
        tree: the :class:`PointTree` of ``input_points[input_mask]``, built once for all of a
            query's transfers (here when None).
    """
    e, region = experience, settings.region
    targets = e.vdnoc[e.roi]
    if len(targets) < MIN_ROI_POINTS:
        return TransferFailure("no-roi", e.id)
    values = predicted_vdnoc[input_mask].astype(np.float64)
    near, _ = cKDTree(targets).query(values, distance_upper_bound=settings.theta_c)
    matched = np.isfinite(near)
    if matched.sum() < MIN_ROI_POINTS:
        return TransferFailure("no-roi", e.id)
    object_points = input_points[input_mask]
    tree = PointTree(object_points) if tree is None else tree
    experience_points = view_points(e.depth_crop, e.mask, e.K_crop)
    T, fitness = align_experience(
        object_points, values, matched, e, experience_points, settings, tree
    )
    grasp = T @ e.T_cam_grasp
    offset_e = surface_offset(experience_points, e.T_cam_grasp, e.width, region)
    offset_i = surface_offset(object_points, grasp, e.width, region)
    if offset_e is None or offset_i is None:
        return TransferFailure("no-surface", e.id)
    stand_off = (offset_i - offset_e) * grasp[:3, 2]
    grasp[:3, 3] += stand_off
    width = fitted_width(object_points, grasp, e.width, settings)
    if width > settings.max_width:
        return TransferFailure("too-wide", e.id)
    roi_input = np.zeros(input_mask.shape, dtype=bool)
    roi_input[input_mask] = matched
    agreement = 1.0
    if settings.agreement_distance is not None:
        T[:3, 3] += stand_off  # the transform the grasp was given
        agreement = surface_agreement(experience_points, tree, T, settings.agreement_distance)
        if agreement == 0.0:
            return TransferFailure("disagrees", e.id)
    return GraspProposal(
        T_cam_grasp=grasp,
        width=float(width),
        score=float(np.exp(-distance) * agreement),
        distance=float(distance),
        experience_id=e.id,
        roi_input=roi_input,
        icp_fitness=fitness,
        agreement=agreement,
    )
