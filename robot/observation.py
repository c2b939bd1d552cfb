"""What a grasp method is given and what it answers: :class:`Observation` and :class:`Proposals`
(the interface every method of :mod:`robot.methods` and a user's :mod:`robot.user_method` share).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from render.preprocess import surface_normals
from robot.baselines import Candidate
from robot.segmentation import Segmentation


@dataclass
class Observation:
    """What a method sees: depth (H, W) metres, K (3, 3), the object's segmentation, and the
    head camera's pose T_world_camera (4, 4) (OpenCV camera frame in the z-up world; None where
    the caller has no robot scene)."""

    depth: np.ndarray
    K: np.ndarray
    segmentation: Segmentation
    T_world_camera: np.ndarray | None = None

    @functools.cached_property
    def normals(self) -> np.ndarray:
        """(N, 3) unit normals of the segmented points (the mask's pixels in row-major order),
        computed once however many methods (``fused``: both) ask."""
        seg = self.segmentation
        return surface_normals(self.depth, seg.mask, self.K)[seg.mask].astype(np.float64)


@dataclass
class Proposals:
    """A method's answer: candidates best first, plus what DGCM-Net measured (if it ran).

    Attributes:
        candidates: camera-frame grasps, best first.
        nearest_distance: ||f_i - f_e|| of the nearest experience (inf when none / not used).
        timings_ms: milliseconds per stage.
        source: the method whose candidates these are (the incremental method switches).
        sets: the candidate sets a combining method ranked, by method name (``fused``'s
            ``antipodal`` and ``dgcm``), each best first; empty for a single method.
        failure: ``(reason, detail)`` when the method failed to answer (a user's function
            raised, 'method-error', or returned no grasps, 'no-proposal', or something that is
            not grasps, 'bad-proposal'); None when it answered.
    """

    candidates: list[Candidate]
    nearest_distance: float = float("inf")
    timings_ms: dict[str, float] = field(default_factory=dict)
    source: str = ""
    sets: dict[str, list[Candidate]] = field(default_factory=dict)
    failure: tuple[str, str] | None = None
