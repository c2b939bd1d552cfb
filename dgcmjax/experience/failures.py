"""Learning from failures: failed grasp attempts kept as negative experiences, and the rule that
turns away a proposed grasp that repeats one.

A failed attempt is stored as any experience is (its view, the executed grasp, the rotated
duplicates), with ``outcome == "failed"``; retrieval for transfer never returns it
(``ExperienceDB.knn``), :meth:`ExperienceDB.knn_failures` searches those rows alone.

The rule (docs/design.md, "Learning from failures"): for a query view, the ``k`` failed views
nearest by descriptor distance, and within ``max_distance`` of it, are the failures in its
neighbourhood; each one's grasp is carried onto the query view exactly as a success's is
(:class:`dgcmjax.experience.proposer.GraspProposer` on the failed rows: decoder, then
:func:`dgcmjax.experience.transfer.transfer_grasp`). A candidate grasp *matches* a failure when
its origin lies within ``distance_m`` of the carried grasp's and its rotation within
``angle_deg`` of it, a turn of 180 degrees about the approach (the two fingers swapped) counting
as the same grasp (:func:`dgcmjax.experience.clustering.grasp_distance`). Frames: the query's
camera frame (OpenCV), metres.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dgcmjax.experience.clustering import grasp_distance
from dgcmjax.experience.proposer import NEAREST_K, GraspProposer
from dgcmjax.experience.record import Experience
from dgcmjax.experience.transfer import DEFAULT_SETTINGS, GraspProposal, TransferSettings

MATCH_DISTANCE_M = 0.015  # a candidate this near a carried failure's origin ...
MATCH_ANGLE_DEG = 20.0  # ... and turned this little from it (fingers swapped alike) repeats it
FAILURE_K = NEAREST_K  # failed views searched per query, as the proposer searches successes
# Descriptor distance within which a failed view is the query's neighbour: the incremental
# protocol's switch to DGCM-Net (configs/trials/paper.py), as near as a success must be to be used.
FAILURE_DISTANCE = 0.9


def matches(
    T_cam_grasp: np.ndarray,
    failure: np.ndarray,
    distance_m: float = MATCH_DISTANCE_M,
    angle_deg: float = MATCH_ANGLE_DEG,
) -> bool:
    """Whether the (4, 4) grasp repeats the (4, 4) ``failure`` (same frame): origins within
    ``distance_m`` metres and rotations within ``angle_deg`` degrees, fingers swapped or not."""
    dt, dr = grasp_distance(failure, T_cam_grasp)
    return dt <= distance_m and dr <= angle_deg


def rejected(
    grasps: Sequence[np.ndarray],
    failures: Sequence[np.ndarray],
    distance_m: float = MATCH_DISTANCE_M,
    angle_deg: float = MATCH_ANGLE_DEG,
) -> list[bool]:
    """For each (4, 4) grasp, whether it :func:`matches` any of the (4, 4) ``failures``."""
    return [any(matches(T, f, distance_m, angle_deg) for f in failures) for T in grasps]


def tried_last(items: Sequence, flags: Sequence[bool]) -> list:
    """``items`` with those flagged (repeats of a failure) moved behind the others, each part in
    its own order."""
    pairs = list(zip(items, flags, strict=True))
    return [x for x, bad in pairs if not bad] + [x for x, bad in pairs if bad]


def neighbouring(
    carried: Sequence[GraspProposal], max_distance: float = FAILURE_DISTANCE
) -> list[np.ndarray]:
    """The (4, 4) poses of the carried failures whose views lie within ``max_distance``
    (descriptor distance ||f_i - f_e||) of the query."""
    return [p.T_cam_grasp for p in carried if p.distance <= max_distance]


class FailedRows:
    """An experience store's failed rows as a store of their own (``knn``, ``get_many``): what
    :class:`GraspProposer` retrieves from to carry failures onto a view."""

    def __init__(self, store) -> None:
        self.store = store

    def knn(self, query: np.ndarray, k: int = FAILURE_K) -> tuple[np.ndarray, np.ndarray]:
        return self.store.knn_failures(query, k)

    def get_many(self, ids: Sequence[int]) -> list[Experience]:
        return self.store.get_many(ids)


@dataclass
class FailureMemory:
    """The failed attempts of an experience database and the rule that rejects their repeats.

    Attributes:
        model: the inference model of the database. store: an ``ExperienceDB`` (its failed rows).
        k, max_distance: the neighbourhood (failed views searched, descriptor distance).
        distance_m, angle_deg: the match (metres, degrees). settings: the transfer's.
    """

    model: object
    store: object
    k: int = FAILURE_K
    max_distance: float = FAILURE_DISTANCE
    distance_m: float = MATCH_DISTANCE_M
    angle_deg: float = MATCH_ANGLE_DEG
    settings: TransferSettings = DEFAULT_SETTINGS

    def carried(self, depth: np.ndarray, mask: np.ndarray, K: np.ndarray) -> list[np.ndarray]:
        """(4, 4) camera-frame poses of the neighbouring failures' grasps carried onto this
        view (depth (H, W) metres, mask (H, W) bool, K (3, 3)); none while nothing failed."""
        if self.store.count("failed") == 0:
            return []
        proposer = GraspProposer(self.model, FailedRows(self.store), self.k, self.settings)
        result = proposer.propose(depth, mask, K)
        return neighbouring(result.proposals, self.max_distance)

    def rejected(self, grasps: Sequence[np.ndarray], failures: Sequence[np.ndarray]) -> list[bool]:
        """:func:`rejected` with this memory's match."""
        return rejected(grasps, failures, self.distance_m, self.angle_deg)
