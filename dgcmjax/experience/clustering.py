"""Grasp clustering, fusion with a baseline's candidates, and the offline grasp metric.

A parallel-jaw grasp turned by 180 degrees about its approach (z) is the same grasp (the fingers
swap), so distances take the nearer of the two and poses are aligned before averaging.

Frames: (4, 4) camera-frame poses, metres, degrees where named.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

CLUSTER_TRANSLATION_M = 0.05  # paper: grasps within 5 cm ...
CLUSTER_ROTATION_DEG = 15.0  # ... and 15 degrees are one cluster
FLIP_Z = np.diag([-1.0, -1.0, 1.0])  # 180 degrees about the gripper's approach


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a (3, 3) rotation, degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def aligned_rotation(R: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """``R`` or ``R`` flipped about its approach, whichever is nearer ``reference``."""
    flipped = R @ FLIP_Z
    if rotation_angle_deg(reference.T @ flipped) < rotation_angle_deg(reference.T @ R):
        return flipped
    return R


def grasp_distance(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    """(translation in metres, rotation in degrees) between two grasp poses (4, 4), with the
    finger swap ignored."""
    R = aligned_rotation(b[:3, :3], a[:3, :3])
    return float(np.linalg.norm(a[:3, 3] - b[:3, 3])), rotation_angle_deg(a[:3, :3].T @ R)


def is_near(
    a: np.ndarray,
    b: np.ndarray,
    translation_m: float = CLUSTER_TRANSLATION_M,
    rotation_deg: float = CLUSTER_ROTATION_DEG,
) -> bool:
    dt, dr = grasp_distance(a, b)
    return dt <= translation_m and dr <= rotation_deg


def mean_pose(poses: Sequence[np.ndarray], weights: Sequence[float] | None = None) -> np.ndarray:
    """Weighted mean of (4, 4) grasp poses: mean translation, and the rotation nearest the mean
    of the (flip-aligned) rotation matrices (chordal L2 mean, projected onto SO(3) by SVD)."""
    w = np.ones(len(poses)) if weights is None else np.asarray(weights, dtype=np.float64)
    reference = poses[0][:3, :3]
    rotations = [aligned_rotation(p[:3, :3], reference) for p in poses]
    M = sum(wk * Rk for wk, Rk in zip(w, rotations, strict=True))
    U, _, Vt = np.linalg.svd(M)
    R = U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.average([p[:3, 3] for p in poses], axis=0, weights=w)
    return T


@dataclass
class GraspCluster:
    """Grasps within 5 cm / 15 degrees of the cluster's first (best) member.

    Attributes:
        T_cam_grasp: (4, 4) mean pose of the members. width: their widest opening.
        score: summed score of the members. members: indices into the clustered list.
    """

    T_cam_grasp: np.ndarray
    width: float
    score: float
    members: list[int]


def cluster_grasps(
    poses: Sequence[np.ndarray],
    widths: Sequence[float],
    scores: Sequence[float],
    translation_m: float = CLUSTER_TRANSLATION_M,
    rotation_deg: float = CLUSTER_ROTATION_DEG,
) -> list[GraspCluster]:
    """Greedy clustering (paper): in order of score, each grasp joins the first cluster whose
    seed is within the thresholds, else seeds a new one. Clusters come sorted by summed score,
    best first; each one's pose is the score-weighted mean of its members."""
    order = np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")
    groups: list[list[int]] = []
    for k in order:
        for group in groups:
            if is_near(poses[group[0]], poses[k], translation_m, rotation_deg):
                group.append(int(k))
                break
        else:
            groups.append([int(k)])
    clusters = [
        GraspCluster(
            T_cam_grasp=mean_pose([poses[k] for k in g], [scores[k] for k in g]),
            width=float(max(widths[k] for k in g)),
            score=float(sum(scores[k] for k in g)),
            members=g,
        )
        for g in groups
    ]
    return sorted(clusters, key=lambda c: -c.score)


def fuse_scores(
    candidate_poses: Sequence[np.ndarray],
    candidate_scores: Sequence[float],
    experience_poses: Sequence[np.ndarray],
    experience_scores: Sequence[float],
    translation_m: float = CLUSTER_TRANSLATION_M,
    rotation_deg: float = CLUSTER_ROTATION_DEG,
) -> np.ndarray:
    """The paper's GPD + DGCM-Net rule: (N,) final scores of a baseline's candidates.

    The baseline's scores are normalised to [0, 1] (min-max; all 1 when they are equal); a
    candidate's experience score is the mean score of the DGCM-Net proposals within 5 cm and
    15 degrees of it (0 when none is); the final score is the mean of the two.
    """
    s = np.asarray(candidate_scores, dtype=np.float64)
    span = s.max() - s.min() if len(s) else 0.0
    normalised = (s - s.min()) / span if span > 0 else np.ones_like(s)
    experience = experience_support(
        candidate_poses, experience_poses, experience_scores, translation_m, rotation_deg
    )
    return (normalised + experience) / 2


def experience_support(
    poses: Sequence[np.ndarray],
    experience_poses: Sequence[np.ndarray],
    experience_scores: Sequence[float],
    translation_m: float = CLUSTER_TRANSLATION_M,
    rotation_deg: float = CLUSTER_ROTATION_DEG,
) -> np.ndarray:
    """(N,) the paper's experience term of N grasp poses: the mean score of the experience's
    proposals within 5 cm and 15 degrees of each (0 when none is)."""
    support = np.zeros(len(poses))
    for k, pose in enumerate(poses):
        near = [
            score
            for other, score in zip(experience_poses, experience_scores, strict=True)
            if is_near(pose, other, translation_m, rotation_deg)
        ]
        support[k] = np.mean(near) if near else 0.0
    return support


def grasp_error(predicted: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """The offline metric's errors: translation (metres) and rotation about the gripper's x and y
    (degrees: the angle between the approach axes; rotation about z is ignored, as the paper)."""
    dz = float(np.clip(predicted[:3, 2] @ truth[:3, 2], -1.0, 1.0))
    return float(np.linalg.norm(predicted[:3, 3] - truth[:3, 3])), float(np.degrees(np.arccos(dz)))


def grasp_is_correct(
    predicted: np.ndarray,
    truth: np.ndarray,
    translation_m: float = 0.05,
    rotation_deg: float = 15.0,
) -> bool:
    """The paper's offline criterion: translation < 5 cm and x/y rotation < 15 degrees."""
    dt, dr = grasp_error(predicted, truth)
    return dt < translation_m and dr < rotation_deg
