"""Whole-body inverse kinematics of the HSR-like robot for a target pose of ``grasp_site``.

The base (odom_x, odom_y, odom_t) and the five arm joints are solved together
(``robot.hsr.WHOLE_BODY_JOINTS``, 8 dof for a 6-d pose) by mink: each step is one quadratic
program (daqp) of

- a ``FrameTask`` on ``grasp_site`` (position and orientation);
- a small ``PostureTask`` that settles the two redundant dof towards a reference posture (the
  base where it starts, the arm in its neutral posture): small against the frame task, it costs
  the pose a few micrometres at most, while in the frame task's null space it is all the QP
  minimises, so it settles the redundancy at full step;
- the joint limits (``ConfigurationLimit`` over the whole-body joints, ``IKConfig.joint_margin``
  inside them) and the base's travel around where it starts (:class:`BaseTravelLimit`);
- every other dof (torso, head, fingers, the object's free joint) frozen by a
  ``DofFreezingTask`` equality constraint;

from a few seeds (the start posture and reaching postures), keeping the successful solution of
least posture cost.

Everything runs on a scratch ``MjData`` (mink's ``Configuration``): the simulation's data is never
touched. Failure is reported, never hidden: ``IKResult.success`` is False when the tolerances are
not met within the iteration budget, and the errors say by how much.

Units: metres and radians. Poses are (4, 4) ``T_world_site`` (docs/design.md section 2: the site
frame is the gripper frame).
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import mink
import mujoco
import numpy as np

from robot.hsr import ARM_JOINTS, HSR, NEUTRAL, WHOLE_BODY_JOINTS

QP_SOLVER = "daqp"


@dataclass(frozen=True)
class IKResult:
    """Outcome of one IK solve.

    Attributes:
        qpos: (8,) values of ``joint_names`` (metres / radians) of the best configuration found.
        position_error_m: distance between the site and the target position there.
        rotation_error_rad: angle of the rotation between the site and the target frames there.
        success: both errors within the solver's tolerances.
        iterations: QP steps used by the returned seed.
        joint_names: names of the joints of ``qpos`` (``WHOLE_BODY_JOINTS``).
    """

    qpos: np.ndarray
    position_error_m: float
    rotation_error_rad: float
    success: bool
    iterations: int = 0
    joint_names: tuple[str, ...] = WHOLE_BODY_JOINTS


@dataclass(frozen=True)
class IKConfig:
    """Solver parameters.

    Attributes:
        position_tolerance: success threshold on the position error, metres.
        rotation_tolerance: success threshold on the rotation error, radians.
        max_iterations: QP steps per seed.
        stall_iterations: stop a seed when its error has not improved for this many steps.
        polish_iterations: steps taken once within tolerance (each settles the redundancy and
            shrinks the error further).
        orientation_cost: FrameTask weight of one radian of rotation error, in metres of position
            error (position cost 1).
        frame_damping: FrameTask's Levenberg-Marquardt damping (unitless): keeps the steps
            towards an unreachable target bounded.
        posture_cost: scale of the PostureTask's costs, ``posture_cost * sqrt(posture_weights)``
            per joint (per metre or radian from the reference), small against the frame task.
        posture_weights: (8,) weight of each joint's squared distance from the reference posture
            (base x, y, yaw, then arm lift, flex, roll, wrist flex, wrist roll): the base is held
            near where it starts (turning is cheaper than driving), the lift is free, the arm
            loosely held near ``reference_arm``; also the cost that ranks the solutions.
        reference_arm: (5,) arm posture (lift, flex, roll, wrist flex, wrist roll) the
            redundancy is pulled towards: the neutral posture.
        joint_margin: solutions stay this far inside the joint limits (metres or radians).
        base_travel: (x, y, yaw) bounds of the base's motion from where it starts (metres,
            metres, radians): the robot stands at its table, it does not drive off.
    """

    position_tolerance: float = 5e-4
    rotation_tolerance: float = math.radians(0.25)
    max_iterations: int = 60
    stall_iterations: int = 8
    polish_iterations: int = 2
    orientation_cost: float = 0.2
    frame_damping: float = 1.0
    posture_cost: float = 1e-3
    posture_weights: tuple[float, ...] = (5.0, 5.0, 1.0, 0.0, 0.1, 0.1, 0.1, 0.1)
    reference_arm: tuple[float, ...] = tuple(NEUTRAL[n] for n in ARM_JOINTS)
    joint_margin: float = 1e-3
    base_travel: tuple[float, float, float] = (0.6, 0.6, math.pi / 2)


#: Arm postures (lift, flex, roll, wrist flex, wrist roll) that seed the solver besides the start:
#: hand down in front, hand forward level, hand forward tilted down, arm down and hand level.
REACH_SEEDS: tuple[tuple[float, ...], ...] = (
    (0.35, -math.pi / 2, 0.0, -math.pi / 2, 0.0),
    (0.2, -math.pi / 2, 0.0, 0.0, 0.0),
    (0.3, -1.2, 0.0, -0.8, 0.0),
    (0.3, -2.0, 0.0, 0.43, 0.0),
)
#: Where the seeds put the target relative to the base: (forward, left) metres.
REACH_OFFSET = (0.55, 0.08)


def _rotation_error(R_target: np.ndarray, R: np.ndarray) -> float:
    """Angle (radians) of the rotation taking frame ``R`` (3, 3) to ``R_target`` (3, 3)."""
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(R_target @ R.T).ravel())
    vel = np.empty(3)
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return float(np.linalg.norm(vel))


class BaseTravelLimit(mink.Limit):
    """Box on the base's (x, y, yaw) dof: ``lower <= q_base + dq <= upper`` (metres, radians).

    Args:
        model: the compiled scene.
        hsr: the robot's ids in it.
    """

    def __init__(self, model: mujoco.MjModel, hsr: HSR) -> None:
        self._qpos_adr = hsr.wb_qpos_adr[:3]
        rows = np.eye(model.nv)[hsr.wb_dof_adr[:3]]
        self._G = np.vstack([rows, -rows])
        self.lower = np.full(3, -np.inf)
        self.upper = np.full(3, np.inf)

    def compute_qp_inequalities(
        self, configuration: mink.Configuration, dt: float
    ) -> mink.Constraint:
        del dt  # a position bound: the step itself is limited
        q = configuration.data.qpos[self._qpos_adr]
        return mink.Constraint(G=self._G, h=np.concatenate([self.upper - q, q - self.lower]))


def _whole_body_limit_model(model: mujoco.MjModel, hsr: HSR) -> mujoco.MjModel:
    """Copy of ``model`` in which only the whole-body joints are limited (the frozen joints keep
    whatever value they have, in range or not, without making the QP infeasible)."""
    out = copy.deepcopy(model)
    whole_body = set(hsr.wb_dof_adr.tolist())
    for j in range(model.njnt):
        if int(model.jnt_dofadr[j]) not in whole_body:
            out.jnt_limited[j] = 0
    return out


class WholeBodyIK:
    """Whole-body IK for ``grasp_site`` on a scratch copy of the model's data.

    Args:
        model: the compiled scene.
        hsr: the robot's ids in it.
        config: solver parameters.

    Attributes:
        scratch: the ``MjData`` the solver works on (mink's ``Configuration.data``), never the
            simulation's.
        solve_ms: wall time of each ``solve_all`` call so far, milliseconds.
    """

    def __init__(self, model: mujoco.MjModel, hsr: HSR, config: IKConfig | None = None) -> None:
        self.model = model
        self.hsr = hsr
        self.config = config or IKConfig()
        cfg = self.config
        self._configuration = mink.Configuration(model)
        self.scratch = self._configuration.data
        self._frame = mink.FrameTask(
            hsr.site_id,
            "site",
            position_cost=1.0,
            orientation_cost=cfg.orientation_cost,
            lm_damping=cfg.frame_damping,
        )
        posture_cost = np.zeros(model.nv)
        posture_cost[hsr.wb_dof_adr] = cfg.posture_cost * np.sqrt(cfg.posture_weights)
        self._posture = mink.PostureTask(model, cost=posture_cost)
        self._tasks = [self._frame, self._posture]
        self._posture_weights = np.asarray(cfg.posture_weights, dtype=np.float64)
        margin = cfg.joint_margin
        self._limits = [
            mink.ConfigurationLimit(
                _whole_body_limit_model(model, hsr), min_distance_from_limits=margin
            ),
            BaseTravelLimit(model, hsr),
        ]
        whole_body = set(hsr.wb_dof_adr.tolist())
        self._frozen = [
            mink.DofFreezingTask(model, [d for d in range(model.nv) if d not in whole_body])
        ]
        self.lower = hsr.wb_lower + margin
        self.upper = hsr.wb_upper - margin
        self.solve_ms: list[float] = []

    # -- forward kinematics --------------------------------------------------------------------
    def _set(self, q: np.ndarray) -> None:
        self.scratch.qpos[self.hsr.wb_qpos_adr] = q
        self._configuration.update()

    def site_pose(self, q: np.ndarray, qpos: np.ndarray | None = None) -> np.ndarray:
        """(4, 4) ``T_world_site`` at whole-body joints ``q`` (8,), the rest from ``qpos``."""
        if qpos is not None:
            self.scratch.qpos[:] = qpos
        self._set(np.asarray(q, dtype=np.float64))
        return self.hsr.T_world_site(self.scratch)

    def _errors(self, T_target: np.ndarray) -> tuple[float, float]:
        """Position (metres) and rotation (radians) error of the site at the current state."""
        sid = self.hsr.site_id
        pos_err = float(np.linalg.norm(T_target[:3, 3] - self.scratch.site_xpos[sid]))
        R = self.scratch.site_xmat[sid].reshape(3, 3)
        return pos_err, _rotation_error(T_target[:3, :3], R)

    # -- solving -------------------------------------------------------------------------------
    def _solve_from(
        self, T_target: np.ndarray, q0: np.ndarray
    ) -> tuple[np.ndarray, float, float, int]:
        """(q (8,), position error, rotation error, steps) of the best state reached from
        ``q0``; the frame task's target and the posture's reference are set by the caller."""
        cfg = self.config
        self._set(np.clip(q0, self.lower, self.upper))
        adr = self.hsr.wb_qpos_adr
        best: tuple[np.ndarray, float, float, int] = (
            self.scratch.qpos[adr].copy(),
            np.inf,
            np.inf,
            0,
        )
        best_cost, since, polished = np.inf, 0, -1
        for it in range(cfg.max_iterations + 1):
            pos_err, rot_err = self._errors(T_target)
            cost = pos_err + cfg.orientation_cost * rot_err
            if cost < best_cost - 1e-12:
                best_cost, since = cost, 0
                best = (self.scratch.qpos[adr].copy(), pos_err, rot_err, it)
            else:
                since += 1
            if pos_err <= cfg.position_tolerance and rot_err <= cfg.rotation_tolerance:
                polished += 1
            if polished >= cfg.polish_iterations or since >= cfg.stall_iterations:
                break
            try:
                velocity = mink.solve_ik(
                    self._configuration,
                    self._tasks,
                    dt=1.0,
                    solver=QP_SOLVER,
                    limits=self._limits,
                    constraints=self._frozen,
                )
            except mink.NoSolutionFound:
                break
            self._configuration.integrate_inplace(velocity, 1.0)
        return best

    def seeds(self, q_start: np.ndarray, T_target: np.ndarray) -> list[np.ndarray]:
        """Starting configurations (8,) for a target: the start, and each of ``REACH_SEEDS``
        with the base where it is and with the base turned and moved to have the target at
        ``REACH_OFFSET``."""
        out = [q_start.copy()]
        x, y, yaw = q_start[:3]
        t = T_target[:3, 3]
        heading = math.atan2(t[1] - y, t[0] - x)
        c, s = math.cos(heading), math.sin(heading)
        fwd, left = REACH_OFFSET
        moved = (t[0] - c * fwd + s * left, t[1] - s * fwd - c * left, heading)
        for arm in REACH_SEEDS:
            out.append(np.concatenate([[x, y, yaw], arm]))
            out.append(np.concatenate([moved, arm]))
        return out

    def solve_all(
        self,
        T_world_target: np.ndarray,
        qpos: np.ndarray,
        seeds: Sequence[np.ndarray] | None = None,
        reference: np.ndarray | None = None,
    ) -> list[IKResult]:
        """One result per seed, successes first in order of posture cost (distinct solutions are
        what a caller with more constraints, e.g. collisions, can choose among).

        Args:
            T_world_target: (4, 4) target pose of the site (gripper frame) in the world frame.
            qpos: (nq,) configuration to start from; its whole-body joints are the first seed and
                its base pose the centre of the base's travel; other joints (torso, head,
                fingers, object) are kept.
            seeds: (8,) starting configurations; default ``self.seeds(...)``.
            reference: (8,) posture the redundancy is pulled towards; default the start's base
                and ``IKConfig.reference_arm``.

        Raises:
            ValueError: ``T_world_target`` is not a finite (4, 4) array.
        """
        started = time.perf_counter()
        T = np.asarray(T_world_target, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"T_world_target must be a finite (4, 4) pose, got shape {T.shape}")
        cfg = self.config
        self.scratch.qpos[:] = qpos
        q_start = self.hsr.whole_body_q(qpos)
        travel = np.asarray(cfg.base_travel)
        base = self._limits[1]
        self.lower[:3] = base.lower[:] = q_start[:3] - travel
        self.upper[:3] = base.upper[:] = q_start[:3] + travel
        q_ref = (
            np.concatenate([q_start[:3], cfg.reference_arm])
            if reference is None
            else np.asarray(reference, dtype=np.float64)
        )
        posture_target = np.array(qpos, dtype=np.float64)
        posture_target[self.hsr.wb_qpos_adr] = q_ref
        self._posture.set_target(posture_target)
        self._frame.set_target(mink.SE3.from_matrix(T))
        candidates = (
            self.seeds(q_start, T) if seeds is None else [np.asarray(s, float) for s in seeds]
        )
        scored: list[tuple[float, IKResult]] = []
        for seed in candidates:
            q, pos_err, rot_err, its = self._solve_from(T, seed)
            ok = pos_err <= cfg.position_tolerance and rot_err <= cfg.rotation_tolerance
            if ok:
                cost = float(np.sum(self._posture_weights * (q - q_ref) ** 2))
            else:
                cost = 1e6 + pos_err + cfg.orientation_cost * rot_err
            scored.append((cost, IKResult(q, pos_err, rot_err, ok, its)))
        scored.sort(key=lambda item: item[0])
        self.solve_ms.append(1e3 * (time.perf_counter() - started))
        return [result for _, result in scored]

    def solve(
        self,
        T_world_target: np.ndarray,
        qpos: np.ndarray,
        seeds: Sequence[np.ndarray] | None = None,
        reference: np.ndarray | None = None,
    ) -> IKResult:
        """Whole-body joints that put ``grasp_site`` at ``T_world_target`` (arguments as
        ``solve_all``): the successful solution of least posture cost, or (success False) the
        configuration that came closest."""
        return self.solve_all(T_world_target, qpos, seeds, reference)[0]

    def reachable(self, T_world_target: np.ndarray, qpos: np.ndarray) -> bool:
        """Whether the site can reach ``T_world_target`` (4, 4) from ``qpos`` (nq,)."""
        return self.solve(T_world_target, qpos).success
