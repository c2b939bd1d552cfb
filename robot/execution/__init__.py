"""Grasp trials decided by physics: plan with whole-body IK, then drive the robot's position
actuators while stepping the simulation, and judge the outcome from the simulated state.

A trial (``execute_grasp``), as on the real robot (docs/design.md section 6):

1. plan: whole-body IK for the grasp pose and for waypoints on the straight line back to the
   pre-grasp pose ``pregrasp_distance`` (0.2 m) behind it along the approach axis (the gripper is
   symmetric, so the pose turned by pi about the approach axis is tried too); if the pre-grasp is
   low, a via pose above it; every configuration is checked for contacts of the robot with the
   table and of the hand with the object (``robot_contacts`` / ``hand_collides``, on scratch data);
2. move: open the hand to the grasp width plus a margin while the joints' position actuators (the
   base's too) follow an interpolated joint path to the pre-grasp configuration;
3. approach: follow the IK waypoints along the approach line, slowly;
4. close: command the hand shut; its actuator is force-limited (``robot.hsr.GRASP_FORCE``), so the
   fingers squeeze and stop on the object;
5. lift the arm lift joint by ``lift_height`` (5 cm) and hold (1 s).

Outcome reasons: 'success'; 'unreachable' (IK failed for a pose on the way); 'collision' (the robot
touches the table, or pushes the object more than ``push_tolerance`` before closing); 'missed' (the
hand closed without both fingers on the object); 'slipped' (the object is not off the table, or not
touched by both fingers, at the end of the hold); 'unstable' (NaN or a MuJoCo instability warning);
'error' (anything else that went wrong inside, with the exception in ``detail``). ``execute_grasp``
never raises for a bad grasp. Nothing moves the object but contact forces. ``check_grasp`` runs
step 1 alone (no simulation) and says whether a grasp is feasible, or why not.

Units: metres, radians, seconds; poses (4, 4) ``T_world_grasp`` in the gripper frame of
docs/design.md section 2 (z approach, x closing), which is the frame of ``grasp_site``.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TypeVar

import mujoco
import numpy as np

from robot.hsr import HAND_ACTUATOR, MAX_OPENING, WHOLE_BODY_JOINTS
from robot.ik import WholeBodyIK
from robot.scene import Scene

_Result = TypeVar("_Result")

#: Joint speed limits used for the interpolated paths, per whole-body joint (m/s or rad/s).
JOINT_SPEEDS = np.array([0.3, 0.3, 0.8, 0.2, 1.0, 1.2, 1.2, 1.5])
assert len(JOINT_SPEEDS) == len(WHOLE_BODY_JOINTS)


@dataclass(frozen=True)
class ExecutionConfig:
    """Parameters of a trial (metres, radians, seconds).

    Attributes:
        pregrasp_distance: pre-grasp stand-off behind the grasp along the approach axis.
        approach_waypoints: IK waypoints on the approach line (pre-grasp and grasp included).
        via_clearance: the move to the pre-grasp passes above it at least this high over the
            table top (if the pre-grasp is lower).
        open_margin: the hand opens to the grasp width plus this (at most ``MAX_OPENING``).
        approach_speed: speed factor of the approach relative to ``JOINT_SPEEDS``.
        settle_tolerance: a move ends when every whole-body joint is this close to its target ...
        settle_timeout: ... or after this long.
        close_command: hand opening commanded to close (below 0: always squeezing).
        close_timeout: the longest a close may take.
        close_still_time: the fingers count as stopped after this long slower than ...
        close_still_speed: ... this opening speed (m/s).
        lift_height: how far the arm lift joint raises the hand.
        lift_speed: arm lift speed during the lift.
        hold_time: how long the lifted object is held before judging.
        lifted_clearance: lowest point of the object above the table for a success.
        push_tolerance: object displacement before closing that counts as a collision.
        check_every: physics steps between contact / stability checks.
        max_candidates: most grasp configurations tried when planning.
        max_waypoint_jump: largest joint change (m or rad) between approach waypoints.
        observe_every: simulated seconds between calls of ``execute_grasp``'s observer.
    """

    pregrasp_distance: float = 0.2
    approach_waypoints: int = 6
    via_clearance: float = 0.25
    open_margin: float = 0.02
    approach_speed: float = 0.4
    settle_tolerance: float = 2e-3
    settle_timeout: float = 1.0
    close_command: float = -0.03
    close_timeout: float = 1.5
    close_still_time: float = 0.15
    close_still_speed: float = 2e-3
    lift_height: float = 0.05
    lift_speed: float = 0.1
    hold_time: float = 1.0
    lifted_clearance: float = 0.02
    push_tolerance: float = 0.015
    check_every: int = 5
    max_candidates: int = 8
    max_waypoint_jump: float = 0.5
    observe_every: float = 1.0 / 30.0

    def opening(self, width: float) -> float:
        """The hand's opening for a grasp ``width`` wide: ``width + open_margin``, at most
        ``MAX_OPENING`` (metres; a negative width counts as 0)."""
        return float(min(MAX_OPENING, max(float(width), 0.0) + self.open_margin))


@dataclass(frozen=True)
class GraspOutcome:
    """Result of one grasp trial.

    Attributes:
        success: the object was held off the table at the end of the hold.
        reason: 'success', 'unreachable', 'collision', 'missed', 'slipped', 'unstable' or 'error'.
        finger_gap_m: gap between the finger pads at the end (metres; NaN if never closed).
        lifted_m: rise of the object's centre from before the lift to the end (metres).
        timings: wall-clock seconds of each phase reached ('plan', 'move', 'approach', 'close',
            'lift', 'hold') and of the whole trial ('total'); simulated seconds of each phase
            ('<phase>_sim') and of the trial ('sim_time').
        detail: a human-readable account of what decided the outcome.
        object_clearance_m: object's lowest point above the table top at the end (metres).
    """

    success: bool
    reason: str
    finger_gap_m: float
    lifted_m: float
    timings: dict[str, float] = field(default_factory=dict)
    detail: str = ""
    object_clearance_m: float = float("nan")


class TrialAbort(Exception):
    """Ends a trial early with a reason."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


# ------------------------------------------------------------------------------------ contacts


def _contacts_between(
    scene: Scene, qpos: np.ndarray, mine: np.ndarray, others: np.ndarray
) -> list[tuple[int, int]]:
    """Penetrating contacts (geom of ``mine``, geom of ``others``) at configuration ``qpos``
    (nq,), computed on fresh scratch data."""
    d = mujoco.MjData(scene.model)
    d.qpos[:] = qpos
    mujoco.mj_fwdPosition(scene.model, d)
    n = d.ncon
    if n == 0:
        return []
    geoms = np.asarray(d.contact.geom[:n])
    dist = np.asarray(d.contact.dist[:n])
    a_mine, b_mine = np.isin(geoms[:, 0], mine), np.isin(geoms[:, 1], mine)
    a_other, b_other = np.isin(geoms[:, 0], others), np.isin(geoms[:, 1], others)
    hits = ((a_mine & b_other) | (b_mine & a_other)) & (dist < 0.0)
    return [
        (int(g0), int(g1)) if a_mine[k] else (int(g1), int(g0))
        for k, (g0, g1) in enumerate(geoms)
        if hits[k]
    ]


def fingers_touching(scene: Scene, data: mujoco.MjData) -> tuple[bool, bool]:
    """Whether the (left, right) fingers, pad or link, touch the object in ``data``'s contacts.

    This, not the pads' gap, tells a grasp from an empty close: a mug's or bowl's wall is 3-5 mm
    thick, so a firm pinch of it leaves the pads 1-4 mm apart (they sink into it a little). A
    finger counts by any of its geoms: a mug may end squeezed between one pad and the other
    finger's link."""
    geoms = np.asarray(data.contact.geom[: data.ncon])
    on_object = np.isin(geoms, scene.object_geoms)
    bodies = scene.model.geom_bodyid[geoms]

    def touches(pad: int) -> bool:
        finger = bodies == scene.model.geom_bodyid[pad]  # (ncon, 2): a geom of the pad's body
        return bool(((finger[:, 0] & on_object[:, 1]) | (finger[:, 1] & on_object[:, 0])).any())

    left, right = scene.hsr.pad_geom_ids
    return touches(left), touches(right)


def hand_collides(scene: Scene, qpos: np.ndarray) -> bool:
    """Whether the hand's geoms (wrist roll link, palm, fingers) penetrate the table or the
    object at robot configuration ``qpos`` ((nq,) model qpos, the object where it is in it)."""
    others = np.concatenate([scene.table_geoms, scene.object_geoms])
    return bool(_contacts_between(scene, qpos, scene.hsr.hand_geom_ids, others))


def robot_contacts(scene: Scene, qpos: np.ndarray) -> list[str]:
    """Names 'robot geom/other geom' of penetrating contacts at ``qpos`` (nq,) between any robot
    geom and the table or floor, and between the hand and the object; empty when clear."""
    m = scene.model
    env = np.concatenate([scene.table_geoms, [scene.floor_geom]])
    pairs = _contacts_between(scene, qpos, scene.hsr.robot_geom_ids, env)
    pairs += _contacts_between(scene, qpos, scene.hsr.hand_geom_ids, scene.object_geoms)
    name = lambda g: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)  # noqa: E731
    return [f"{name(a)}/{name(b)}" for a, b in pairs]


# ------------------------------------------------------------------------------------ trial


def _translate_along_z(T: np.ndarray, distance: float) -> np.ndarray:
    """Copy of pose ``T`` moved ``distance`` along its own z axis."""
    out = T.copy()
    out[:3, 3] = T[:3, 3] + distance * T[:3, 2]
    return out


def _flip_about_z(T: np.ndarray) -> np.ndarray:
    """Pose ``T`` turned by pi about its z axis (the parallel gripper's symmetry)."""
    return T @ np.diag([-1.0, -1.0, 1.0, 1.0])


def _smoothstep(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


class _Trial:
    """One grasp trial on a scene: planning, driving, monitoring (see the module docstring)."""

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

    def _warning_count(self) -> int:
        w = self.data.warning
        return sum(
            int(w[k].number)
            for k in (
                mujoco.mjtWarning.mjWARN_BADQACC,
                mujoco.mjtWarning.mjWARN_BADQVEL,
                mujoco.mjtWarning.mjWARN_BADQPOS,
            )
        )

    # -- planning ------------------------------------------------------------------------------
    def plan(
        self, T_grasp: np.ndarray, opening: float
    ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Joint paths (lists of (8,) configurations): current -> pre-grasp (via a pose above it
        when it is low), and pre-grasp -> grasp along the approach line.

        Grasp configurations of both symmetric poses are tried in order of cost (posture
        regularisation plus time to get there), the first whose whole plan is reachable and
        collision-free wins.

        Raises:
            TrialAbort: 'unreachable' or 'collision' when no candidate works.
        """
        qpos = self.data.qpos.copy()
        q_now = self.hsr.whole_body_q(qpos)
        candidates: list[tuple[float, np.ndarray, np.ndarray]] = []
        for T in (T_grasp, _flip_about_z(T_grasp)):
            for rank, result in enumerate(self.ik.solve_all(T, qpos)):
                if not result.success:
                    break
                if any(np.max(np.abs(result.qpos - q)) < 0.05 for _, _, q in candidates):
                    continue
                travel = float(np.max(np.abs(result.qpos - q_now) / JOINT_SPEEDS))
                candidates.append((rank + travel, T, result.qpos))
        if not candidates:
            raise TrialAbort("unreachable", "no IK solution for the grasp pose")
        candidates.sort(key=lambda c: c[0])
        failures: list[TrialAbort] = []
        for _, T, q_grasp in candidates[: self.cfg.max_candidates]:
            try:
                return self._plan_from(T, q_grasp, qpos, opening)
            except TrialAbort as abort:
                failures.append(abort)
        # Report the most telling failure: a collision before an unreachable approach.
        failures.sort(key=lambda a: a.reason != "collision")
        raise failures[0]

    def _plan_from(
        self, T_grasp: np.ndarray, q_grasp: np.ndarray, qpos: np.ndarray, opening: float
    ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Plan for one grasp configuration (see ``plan``)."""
        cfg = self.cfg
        self._check_clear(q_grasp, qpos, opening, "grasp configuration")
        n = max(2, cfg.approach_waypoints)
        line = [q_grasp]
        for k in range(1, n):  # from the grasp backwards to the pre-grasp
            back = cfg.pregrasp_distance * k / (n - 1)
            T = _translate_along_z(T_grasp, -back)
            prev = line[-1]
            start = self.hsr.with_whole_body_q(qpos, prev)
            result = self.ik.solve(T, start, seeds=[prev], reference=prev)
            if not result.success:
                raise TrialAbort(
                    "unreachable",
                    f"no IK solution {back:.3f} m back along the approach "
                    f"(error {result.position_error_m * 1e3:.1f} mm, "
                    f"{math.degrees(result.rotation_error_rad):.1f} deg)",
                )
            if np.max(np.abs(result.qpos - prev)) > cfg.max_waypoint_jump:
                raise TrialAbort(
                    "unreachable", f"the approach line is not continuous {back:.3f} m back"
                )
            line.append(result.qpos)
        approach = line[::-1]
        pre = approach[0]
        move = [pre]
        T_pre = _translate_along_z(T_grasp, -cfg.pregrasp_distance)
        via_z = self.scene.table_top_z + cfg.via_clearance
        if T_pre[2, 3] < via_z:
            T_via = T_pre.copy()
            T_via[2, 3] = via_z
            via = self.ik.solve(
                T_via, self.hsr.with_whole_body_q(qpos, pre), seeds=[pre], reference=pre
            )
            if via.success:
                move = [via.qpos, pre]
        for k, q in enumerate(move + approach[1:-1]):
            where = "via/pre-grasp" if k < len(move) else f"approach waypoint {k - len(move) + 1}"
            self._check_clear(q, qpos, opening, where)
        return move, approach

    def _check_clear(self, q: np.ndarray, qpos: np.ndarray, opening: float, where: str) -> None:
        hits = robot_contacts(self.scene, self.hsr.with_whole_body_q(qpos, q, opening=opening))
        if hits:
            raise TrialAbort("collision", f"planned {where} in contact: {', '.join(hits)}")

    # -- driving -------------------------------------------------------------------------------
    def _set_target(self, q: np.ndarray) -> None:
        self.target = np.asarray(q, dtype=np.float64).copy()
        self.hsr.set_whole_body_ctrl(self.data.ctrl, self.target)

    def _check(self, phase: str) -> None:
        d = self.data
        if self.observer is not None and d.time >= self.next_observation:
            self.next_observation = d.time + self.cfg.observe_every
            self.observer(phase)
        if self._warning_count() > self.warnings0 or not np.isfinite(d.qpos).all():
            raise TrialAbort("unstable", f"physics went unstable during {phase}")
        if self.checking_push:
            moved = np.linalg.norm(self.scene.object_pose()[:3, 3] - self.object_start[:3, 3])
            if moved > self.cfg.push_tolerance:
                raise TrialAbort(
                    "collision", f"the object was pushed {moved * 1e3:.0f} mm during {phase}"
                )
            n = d.ncon
            if n:
                geoms = np.asarray(d.contact.geom[:n])
                robot = np.isin(geoms, self.hsr.robot_geom_ids)
                env = np.isin(geoms, self.check_objects)
                touching = (robot[:, 0] & env[:, 1]) | (robot[:, 1] & env[:, 0])
                if touching.any():
                    k = int(np.flatnonzero(touching)[0])
                    names = [
                        mujoco.mj_id2name(self.model, mujoco.mjtObj.mjOBJ_GEOM, int(g))
                        for g in geoms[k]
                    ]
                    raise TrialAbort("collision", f"{names[0]} touched {names[1]} during {phase}")

    def _run(self, seconds: float, phase: str) -> None:
        steps = max(1, round(seconds / self.dt))
        every = self.cfg.check_every
        for start in range(0, steps, every):
            mujoco.mj_step(self.model, self.data, min(every, steps - start))
            self._check(phase)

    def _drive(self, path: Sequence[np.ndarray], speed: float, phase: str) -> None:
        """Follow joint waypoints (8,) from the current target, piecewise linear in joint space
        with a smooth start and stop, then wait for the joints to arrive."""
        points = [self.target] + [np.asarray(p, dtype=np.float64) for p in path]
        durations = np.array(
            [np.max(np.abs(b - a) / (JOINT_SPEEDS * speed)) for a, b in itertools.pairwise(points)]
        )
        durations = np.maximum(durations, 1e-3)
        total = float(durations.sum()) * 1.5  # smoothstep peaks at 1.5x the mean speed
        ends = np.cumsum(durations) / durations.sum()
        steps = max(1, math.ceil(total / self.dt))
        every = self.cfg.check_every
        for start in range(0, steps, every):
            s = _smoothstep((start + every) / steps)
            k = int(np.searchsorted(ends, s, side="left"))
            k = min(k, len(durations) - 1)
            s0 = ends[k - 1] if k > 0 else 0.0
            u = (s - s0) / (ends[k] - s0)
            self.hsr.set_whole_body_ctrl(
                self.data.ctrl, points[k] + u * (points[k + 1] - points[k])
            )
            mujoco.mj_step(self.model, self.data, min(every, steps - start))
            self._check(phase)
        self._set_target(points[-1])
        self._settle(phase)

    def _settle(self, phase: str) -> None:
        every = self.cfg.check_every
        for _ in range(int(self.cfg.settle_timeout / (every * self.dt))):
            q = self.hsr.whole_body_q(self.data.qpos)
            if np.max(np.abs(q - self.target)) < self.cfg.settle_tolerance:
                return
            mujoco.mj_step(self.model, self.data, every)
            self._check(phase)

    def _close(self) -> float:
        """Close the hand until the fingers stop; return the pad gap (metres)."""
        cfg = self.cfg
        hand = self.hsr.actuator_id[HAND_ACTUATOR]
        self.data.ctrl[hand] = cfg.close_command
        every = cfg.check_every
        still, t = 0.0, 0.0
        tendon = self.hsr.tendon_id
        while t < cfg.close_timeout:
            mujoco.mj_step(self.model, self.data, every)
            t += every * self.dt
            self._check("close")
            if abs(self.data.ten_velocity[tendon]) < cfg.close_still_speed:
                still += every * self.dt
                if still >= cfg.close_still_time:
                    break
            else:
                still = 0.0
        mujoco.mj_forward(self.model, self.data)
        return self.hsr.finger_gap(self.data)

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
            if not all(fingers_touching(self.scene, self.data)):
                raise TrialAbort(
                    "missed", f"the fingers closed to {gap * 1e3:.1f} mm, {self._fingers()}"
                )
            z0 = self.scene.object_pose()[2, 3]
            lift = self.target.copy()
            i = WHOLE_BODY_JOINTS.index("arm_lift_joint")
            lift[i] = min(lift[i] + cfg.lift_height, self.hsr.wb_upper[i])
            speed = cfg.lift_speed / JOINT_SPEEDS[i]
            self._timed("lift", self._drive, [lift], speed, "the lift")
            self._timed("hold", self._run, cfg.hold_time, "the hold")
            mujoco.mj_forward(self.model, self.data)
            gap = self.hsr.finger_gap(self.data)
            lifted = float(self.scene.object_pose()[2, 3] - z0)
            clearance = self.scene.object_height_above_table()
            if all(fingers_touching(self.scene, self.data)) and clearance >= cfg.lifted_clearance:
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
