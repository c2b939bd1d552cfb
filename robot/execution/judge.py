"""One trial run through its phases and judged: :func:`execute_grasp`, :func:`check_grasp`."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

import mujoco
import numpy as np

from robot.execution.config import JOINT_SPEEDS, ExecutionConfig, GraspOutcome, TrialAbort
from robot.execution.contacts import fingers_touching, held_object
from robot.execution.drive import Driver
from robot.execution.plan import Planner
from robot.hsr import HAND_ACTUATOR, WHOLE_BODY_JOINTS
from robot.ik import WholeBodyIK
from robot.scene import Scene

_Result = TypeVar("_Result")


class _Trial(Planner, Driver):
    """One grasp trial on a scene: planning, driving, monitoring (see the package docstring)."""

    def __init__(
        self,
        scene: Scene,
        config: ExecutionConfig,
        ik: WholeBodyIK,
        observer: Callable[[str], None] | None = None,
    ) -> None:
        self.scene = scene
        self.observer = observer
        self.next_observation = scene.data.time
        self.cfg = config
        self.ik = ik
        self.model, self.data, self.hsr = scene.model, scene.data, scene.hsr
        self.dt = float(self.model.opt.timestep)
        self.timings: dict[str, float] = {}
        self.check_objects = np.concatenate([scene.table_geoms, [scene.floor_geom]])
        self.warnings0 = self._warning_count()
        self.target = np.array(
            [self.data.ctrl[self.hsr.actuator_id[n]] for n in WHOLE_BODY_JOINTS], dtype=np.float64
        )
        self.object_start = scene.object_pose()
        self.checking_push = True  # pushing the object or touching the table aborts the trial

    def _fingers(self) -> str:
        """Which fingers touch the object now, in words."""
        left, right = fingers_touching(self.scene, self.data)
        if left and right:
            return "both fingers on the object"
        if left or right:
            return f"only the {'left' if left else 'right'} finger on the object"
        return "neither finger on the object"

    def _timed(self, name: str, fn: Callable[..., _Result], *args: object) -> _Result:
        t0, sim0 = time.perf_counter(), self.data.time
        try:
            return fn(*args)
        finally:
            self.timings[name] = time.perf_counter() - t0
            self.timings[f"{name}_sim"] = float(self.data.time - sim0)

    def run(self, T_grasp: np.ndarray, width: float) -> GraspOutcome:
        cfg = self.cfg
        sim0 = self.data.time
        gap, lifted, clearance = float("nan"), 0.0, float("nan")
        try:
            opening = cfg.opening(width)
            move, approach = self._timed("plan", self.plan, T_grasp, opening)
            self.data.ctrl[self.hsr.actuator_id[HAND_ACTUATOR]] = opening
            self._timed("move", self._drive, move, 1.0, "the move to the pre-grasp")
            self._timed("approach", self._drive, approach[1:], cfg.approach_speed, "the approach")
            self.checking_push = False  # from here on the object is meant to move
            gap = self._timed("close", self._close)
            held = held_object(self.scene, self.data)  # the object between both fingers
            if held is None:
                raise TrialAbort(
                    "missed", f"the fingers closed to {gap * 1e3:.1f} mm, {self._fingers()}"
                )
            z0 = self.scene.object_pose(held)[2, 3]
            lift = self.target.copy()
            i = WHOLE_BODY_JOINTS.index("arm_lift_joint")
            lift[i] = min(lift[i] + cfg.lift_height, self.hsr.wb_upper[i])
            speed = cfg.lift_speed / JOINT_SPEEDS[i]
            self._timed("lift", self._drive, [lift], speed, "the lift")
            self._timed("hold", self._run, cfg.hold_time, "the hold")
            mujoco.mj_forward(self.model, self.data)
            gap = self.hsr.finger_gap(self.data)
            lifted = float(self.scene.object_pose(held)[2, 3] - z0)
            clearance = self.scene.object_height_above_table(held)
            still_held = held_object(self.scene, self.data) == held
            if still_held and clearance >= cfg.lifted_clearance:
                reason, detail, ok = (
                    "success",
                    f"held {clearance * 1e3:.0f} mm above the table",
                    True,
                )
            else:
                reason, ok = "slipped", False
                detail = (
                    f"object {clearance * 1e3:.0f} mm above the table, pads {gap * 1e3:.1f} mm "
                    f"apart, {self._fingers()}"
                )
        except TrialAbort as abort:
            reason, detail, ok = abort.reason, abort.detail, False
        if np.isfinite(self.data.qpos).all():
            clearance = (
                self.scene.object_height_above_table() if not np.isfinite(clearance) else clearance
            )
        self.timings["sim_time"] = float(self.data.time - sim0)
        return GraspOutcome(
            ok, reason, float(gap), float(lifted), dict(self.timings), detail, float(clearance)
        )


def _validated_pose(T_world_grasp: np.ndarray) -> np.ndarray:
    """``T_world_grasp`` as a (4, 4) float64 array; ValueError unless a finite proper pose."""
    T = np.asarray(T_world_grasp, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ValueError(f"T_world_grasp must be a finite (4, 4) pose, got {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
        raise ValueError("T_world_grasp's rotation is not a proper rotation")
    return T


def check_grasp(
    scene: Scene,
    T_world_grasp: np.ndarray,
    width: float,
    config: ExecutionConfig | None = None,
    ik: WholeBodyIK | None = None,
) -> str | None:
    """Plan a trial without simulating it: None when the grasp is reachable and every planned
    configuration (pre-grasp, approach, grasp) is free of contacts with the table and object,
    else the reason 'unreachable', 'collision' or 'error' (a malformed pose). Nothing in the
    scene's simulation state changes.

    Args: as ``execute_grasp``; (4, 4) ``T_world_grasp`` in the world frame, ``width`` in metres.
    """
    cfg = config or ExecutionConfig()
    try:
        T = _validated_pose(T_world_grasp)
        trial = _Trial(scene, cfg, ik or WholeBodyIK(scene.model, scene.hsr))
        trial.plan(T, cfg.opening(width))
    except TrialAbort as abort:
        return abort.reason
    except Exception:  # a malformed grasp is a verdict, not a crash
        return "error"
    return None


def execute_grasp(
    scene: Scene,
    T_world_grasp: np.ndarray,
    width: float,
    config: ExecutionConfig | None = None,
    ik: WholeBodyIK | None = None,
    observer: Callable[[str], None] | None = None,
) -> GraspOutcome:
    """Run one grasp trial by physics from the scene's current state (call ``scene.reset`` between
    trials).

    Args:
        scene: the scene; its simulation state advances (the robot moves, the object may too).
        T_world_grasp: (4, 4) grasp pose of the gripper frame (``grasp_site``) in the world.
        width: opening the grasp needs between the pads, metres (the hand opens a margin wider).
        config: trial parameters.
        ik: the whole-body IK solver to use (a new one for ``scene`` by default).
        observer: called with the phase name ('the approach', ...) every
            ``config.observe_every`` simulated seconds, e.g. to grab ``scene.render_external``
            frames for a video.

    Returns:
        the outcome; any failure inside becomes an outcome (reason 'error' with the exception in
        ``detail``) rather than an exception.
    """
    t0 = time.perf_counter()
    try:
        T = _validated_pose(T_world_grasp)
        ik = ik or WholeBodyIK(scene.model, scene.hsr)
        trial = _Trial(scene, config or ExecutionConfig(), ik, observer)
        outcome = trial.run(T, float(width))
    except Exception as err:  # a bad grasp must never raise: report it
        outcome = GraspOutcome(
            False, "error", float("nan"), 0.0, {}, f"{type(err).__name__}: {err}"
        )
    outcome.timings["total"] = time.perf_counter() - t0
    return outcome
