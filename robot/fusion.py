"""Fusing DGCM-Net with the antipodal baseline (``--method fused``; docs/design.md section 4).

The paper's rule (:func:`dgcmjax.experience.clustering.fuse_scores`) rescales only the baseline's
candidates: a candidate with no DGCM-Net proposal within 5 cm and 15 degrees keeps half its
score, and since DGCM-Net's grasps and the baseline's rarely coincide, it keeps the baseline's
ranking. The rule here ranks the union of both candidate sets on one scale, so a DGCM-Net grasp
can be chosen over the baseline's, and a baseline grasp over DGCM-Net's:

    fused(c) = (q(c) + e(c)) / 2

q(c) in [0, 1]: the baseline's geometric score of the candidate's pose
(:func:`robot.baselines.pose_quality`; for an antipodal candidate the score the baseline gave its
best member), e(c) in [0, 1]: the paper's experience term, the mean score of DGCM-Net's clusters
within 5 cm and 15 degrees of c, each scoring its members' mean
(:func:`dgcmjax.experience.clustering.experience_support`; a member scores exp(-||f_i - f_e||)
times its transfer's agreement, :mod:`dgcmjax.experience.transfer`). A candidate whose hand fit
fails the baseline's hand checks (too few points between the fingers, a finger inside the object,
the hand through the table, too wide) scores 0, whatever experience says: it is not a grasp of what
the camera sees. A DGCM-Net grasp that the geometry finds poor ranks below a good baseline grasp
when experience is weak (a far nearest neighbour), above it when experience is strong; a baseline
grasp that experience supports ranks above one that it does not.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dgcmjax.experience.clustering import experience_support
from robot.baselines import Candidate, pose_quality


def fused_scores(quality: np.ndarray, support: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(N,) fused scores in [0, 1] from (N,) geometric qualities and (N,) experience support,
    both in [0, 1]: their mean where the (N,) bool hand fit is ``valid``, 0 where it is not."""
    quality, support = np.asarray(quality, np.float64), np.asarray(support, np.float64)
    valid = np.asarray(valid, bool)
    if not quality.shape == support.shape == valid.shape:
        raise ValueError(
            f"quality {quality.shape}, support {support.shape} and valid {valid.shape} "
            "must have one shape (one entry a candidate)"
        )
    return np.where(valid, (quality + support) / 2, 0.0)


def rank_by(candidates: Sequence[Candidate], scores: np.ndarray, kind: str) -> list[Candidate]:
    """``candidates`` rescored with (N,) ``scores``, best first, their kind prefixed with
    ``kind``. Ties are broken by the pose (lexicographically), so the order of the inputs does
    not matter."""
    scores = np.asarray(scores, np.float64)
    keys = [tuple(c.T_cam_grasp.ravel()) for c in candidates]
    order = sorted(range(len(candidates)), key=lambda k: (-scores[k], keys[k]))
    return [
        Candidate(
            candidates[k].T_cam_grasp,
            candidates[k].width,
            float(scores[k]),
            kind=f"{kind}-{candidates[k].kind}",
            support=candidates[k].support,
        )
        for k in order
    ]


def experience_of(dgcm: Sequence[Candidate]) -> np.ndarray:
    """(D,) the mean score of each DGCM-Net cluster's members (exp(-||f_i - f_e||) times the
    transfer's agreement; a cluster's score is their sum, its support their number)."""
    return np.array([c.score / max(c.support, 1) for c in dgcm], dtype=np.float64)


def fuse_union(
    antipodal: Sequence[Candidate],
    dgcm: Sequence[Candidate],
    points: np.ndarray,
    normals: np.ndarray,
    plane: np.ndarray,
) -> list[Candidate]:
    """Both methods' candidates ranked by :func:`fused_scores` (module docstring), best first.

    The experience term is taken over DGCM-Net's clusters as they are proposed (levelled, so
    a levelled cluster supports itself), each scoring its members' mean (:func:`experience_of`).

    Args:
        antipodal, dgcm: the two methods' camera-frame candidates (any order); a DGCM-Net
            candidate's score is its cluster's summed score, its support the cluster's size.
        points: (N, 3) camera-frame object points, metres. normals: (N, 3) unit normals.
        plane: (4,) table plane.
    """
    union = list(antipodal) + list(dgcm)
    if not union:
        return []
    poses = np.stack([c.T_cam_grasp for c in union])
    quality, fit = pose_quality(points, normals, plane, poses)
    support = experience_support(
        list(poses), [c.T_cam_grasp for c in dgcm], list(experience_of(dgcm))
    )
    return rank_by(union, fused_scores(quality, support, fit.valid), "fused")
