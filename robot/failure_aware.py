"""Any method's candidates, with the grasps that repeat a stored failure put last.

:class:`FailureAware` wraps a method of :mod:`robot.methods` (``propose(observation, rng) ->
Proposals``): the candidates that match a failure carried onto the view
(:class:`dgcmjax.experience.failures.FailureMemory`) move behind all the others, in their own
order, so they are tried only when no other is feasible. It keeps what the failure recorder
needs: the last observation and the head camera's pose when it was made.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from dgcmjax.experience.failures import FailureMemory, tried_last
from robot.observation import Observation, Proposals


class FailureAware:
    """``method`` with the candidates that repeat a failure of ``memory`` demoted.

    Attributes:
        last_observation: what the last proposal saw. last_T_world_camera: (4, 4) head camera
            pose then (``camera_pose()``; None without one). last_rejected: how many of its
            candidates matched a failure.
    """

    def __init__(
        self,
        method,
        memory: FailureMemory,
        camera_pose: Callable[[], np.ndarray] | None = None,
    ) -> None:
        self.method, self.memory, self.camera_pose = method, memory, camera_pose
        self.name = method.name
        self.last_observation: Observation | None = None
        self.last_T_world_camera: np.ndarray | None = None
        self.last_rejected = 0

    def record_outcome(self, proposer: str, success: bool) -> None:
        """Pass the last attempt's outcome on to the wrapped method, if it keeps them."""
        if hasattr(self.method, "record_outcome"):
            self.method.record_outcome(proposer, success)

    def propose(self, observation: Observation, rng: np.random.Generator) -> Proposals:
        """The wrapped method's proposals, the candidates that repeat a failure last."""
        self.last_observation = observation
        self.last_T_world_camera = None if self.camera_pose is None else self.camera_pose()
        proposals = self.method.propose(observation, rng)
        start = time.perf_counter()
        failures = []
        if proposals.candidates:
            seg = observation.segmentation
            failures = self.memory.carried(observation.depth, seg.mask, observation.K)
        bad = self.memory.rejected([c.T_cam_grasp for c in proposals.candidates], failures)
        self.last_rejected = sum(bad)
        timings = {**proposals.timings_ms, "failures": (time.perf_counter() - start) * 1e3}
        return replace(
            proposals, candidates=tried_last(proposals.candidates, bad), timings_ms=timings
        )

    def remember_failure(self, record, recorder) -> bool:
        """Store ``record``'s attempt (a trial's or a clutter attempt's: ``success``, ``reason``,
        ``T_world_grasp`` in the world frame, ``width`` in metres) when it failed with its grasp
        executed, through ``recorder(observation, T_cam_grasp, width) -> stored``, in the camera
        frame of what the last proposal saw; whether it was stored."""
        executed = record.T_world_grasp is not None and record.reason != "error"
        if record.success or not executed or self.last_T_world_camera is None:
            return False
        T_cam = np.linalg.inv(self.last_T_world_camera) @ np.asarray(record.T_world_grasp)
        return bool(recorder(self.last_observation, T_cam, float(record.width)))
