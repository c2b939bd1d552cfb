"""Whole-body inverse kinematics of the HSR-like robot for a target pose of ``grasp_site``.

The base (odom_x, odom_y, odom_t) and the five arm joints are solved together
(``robot.hsr.WHOLE_BODY_JOINTS``, 8 dof for a 6-d pose) by Levenberg-Marquardt steps, each one
quadratic program in the eight whole-body dof (``robot.ik_step``, compiled) of

- the site's pose error (position, and orientation at ``IKConfig.orientation_cost`` metres a
  radian), linearised exactly (Gauss-Newton);
- a small posture cost that settles the two redundant dof towards a reference posture (the base
  where it starts, the arm in its neutral posture): small against the pose, it costs the pose a
  few micrometres at most, while in the pose's null space it is all the QP minimises, so it
  settles the redundancy at full step;
- the joint limits (``IKConfig.joint_margin`` inside them) and the base's travel around where it
  starts, as bounds on the step;

every other dof (torso, head, fingers, the object's free joint) keeping its value. From a few seeds
(the start posture and reaching postures), all solved, the successful solution of least posture
cost is kept.

Everything runs on a scratch ``MjData``: the simulation's data is never touched. Failure is
reported, never hidden: ``IKResult.success`` is False when the tolerances are not met within the
iteration budget, and the errors say by how much.

Units: metres and radians. Poses are (4, 4) ``T_world_site`` (docs/design.md section 2: the site
frame is the gripper frame).
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import mujoco
import numpy as np

from robot import ik_step
from robot.hsr import ARM_JOINTS, HSR, WHOLE_BODY_JOINTS
from robot.ik_config import IKConfig, IKResult, reach_seeds

__all__ = ["IKConfig", "IKResult", "WholeBodyIK"]


class WholeBodyIK:
    """Whole-body IK for ``grasp_site`` on a scratch copy of the model's data.

    Args:
        model: the compiled scene.
        hsr: the robot's ids in it.
        config: solver parameters.

    Attributes:
        scratch: the ``MjData`` the solver works on, never the simulation's.
        solve_ms: wall time of each ``solve_all`` call so far, milliseconds.
    """

    def __init__(self, model: mujoco.MjModel, hsr: HSR, config: IKConfig | None = None) -> None:
        self.model = model
        self.hsr = hsr
        self.config = config or IKConfig()
        cfg = self.config
        self.scratch = mujoco.MjData(model)
        self._qpos = self.scratch.qpos  # views of the scratch data, made once
        self._site_xpos = self.scratch.site_xpos[hsr.site_id]
        self._site_xmat = self.scratch.site_xmat[hsr.site_id]
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        self._dq = np.zeros(len(WHOLE_BODY_JOINTS))
        self._dof = np.ascontiguousarray(hsr.wb_dof_adr, dtype=np.int64)
        self._posture_weights = np.asarray(cfg.posture_weights, dtype=np.float64)
        margin = cfg.joint_margin
        self.lower = hsr.wb_lower + margin
        self.upper = hsr.wb_upper - margin
        # rows ik_step.LOWER, UPPER, GAIN, Q_REF, POSTURE_COST2; the base's and Q_REF per solve
        self._bounds = np.zeros((5, len(WHOLE_BODY_JOINTS)))
        self._bounds[ik_step.GAIN] = (1.0, 1.0, 1.0, *[cfg.limit_gain] * len(ARM_JOINTS))
        self._posture_cost2 = cfg.posture_cost**2 * self._posture_weights
        self._bounds[ik_step.POSTURE_COST2] = self._posture_cost2
        self._weights = np.array([cfg.orientation_cost, cfg.frame_damping])
        self.solve_ms: list[float] = []

    # -- forward kinematics --------------------------------------------------------------------
    def _set(self, q: np.ndarray) -> None:
        """Whole-body joints of the scratch data to ``q`` (8,), its kinematics and Jacobian
        quantities (``mj_kinematics``, ``mj_comPos``) updated."""
        self._qpos[self.hsr.wb_qpos_adr] = q
        mujoco.mj_kinematics(self.model, self.scratch)
        mujoco.mj_comPos(self.model, self.scratch)

    def site_pose(self, q: np.ndarray, qpos: np.ndarray | None = None) -> np.ndarray:
        """(4, 4) ``T_world_site`` at whole-body joints ``q`` (8,), the rest from ``qpos``."""
        if qpos is not None:
            self.scratch.qpos[:] = qpos
        self._set(np.asarray(q, dtype=np.float64))
        return self.hsr.T_world_site(self.scratch)

    # -- solving -------------------------------------------------------------------------------
    def _evaluate(self, T_target: np.ndarray, q: np.ndarray) -> tuple[float, float, float]:
        """Position (metres) and rotation (radians) error of the site at ``q`` (8,); the step
        from there (``ik_step.step``) into ``self._dq``, and its largest component."""
        self._set(q)
        mujoco.mj_jacSite(self.model, self.scratch, self._jacp, self._jacr, self.hsr.site_id)
        return ik_step.step(
            self._jacp,
            self._jacr,
            self._site_xpos,
            self._site_xmat,
            self._dof,
            T_target,
            q,
            self._bounds,
            self._weights,
            self._dq,
        )

    def _solve_from(
        self, T_target: np.ndarray, q0: np.ndarray
    ) -> tuple[np.ndarray, float, float, int]:
        """(q (8,), position error, rotation error, steps) of the best state reached from
        ``q0``; the bounds and the posture's reference are set by the caller.

        Steps until a state within tolerance follows a step of at most ``settle_step`` (the
        redundancy settled; else ``polish_iterations`` states within tolerance), or the pose
        error has not improved for ``stall_iterations`` steps. A success is the last state within
        tolerance, refined by ``refine_iterations`` steps without the posture cost (micrometres,
        where the posture's steps in the null space leave the pose a tolerance's fraction off);
        a failure the state closest to the target."""
        cfg = self.config
        q, dq = np.clip(q0, self.lower, self.upper), self._dq
        best: tuple[np.ndarray, float, float, int] = (q.copy(), np.inf, np.inf, 0)
        best_cost, since, polished, settled, found = np.inf, 0, 0, False, False
        for it in range(cfg.max_iterations + 1):
            pos_err, rot_err, step_max = self._evaluate(T_target, q)
            cost = pos_err + cfg.orientation_cost * rot_err
            if pos_err <= cfg.position_tolerance and rot_err <= cfg.rotation_tolerance:
                found, best = True, (q.copy(), pos_err, rot_err, it)
                polished += 1
                if settled or polished >= cfg.polish_iterations:
                    break
            elif not found and cost < best_cost - 1e-12:
                best_cost, since = cost, 0
                best = (q.copy(), pos_err, rot_err, it)
            else:
                since += 1
            if since >= cfg.stall_iterations:
                break
            settled = step_max <= cfg.settle_step
            q += dq
        if not found or cfg.refine_iterations == 0:
            return best
        q, its = best[0], best[3]
        self._bounds[ik_step.POSTURE_COST2] = 0.0
        for _ in range(cfg.refine_iterations):
            self._evaluate(T_target, q)
            q += dq
        self._bounds[ik_step.POSTURE_COST2] = self._posture_cost2
        pos_err, rot_err, _ = self._evaluate(T_target, q)
        if pos_err <= best[1] and rot_err <= cfg.rotation_tolerance:
            return q, pos_err, rot_err, its + cfg.refine_iterations
        return best

    def seeds(self, q_start: np.ndarray, T_target: np.ndarray) -> list[np.ndarray]:
        """Starting configurations (8,) for a target (``robot.ik_config.reach_seeds``)."""
        return reach_seeds(q_start, T_target)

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
        T = np.ascontiguousarray(T_world_target, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"T_world_target must be a finite (4, 4) pose, got shape {T.shape}")
        cfg = self.config
        self.scratch.qpos[:] = qpos
        q_start = self.hsr.whole_body_q(qpos)
        travel = np.asarray(cfg.base_travel)
        self.lower[:3] = q_start[:3] - travel
        self.upper[:3] = q_start[:3] + travel
        q_ref = (
            np.concatenate([q_start[:3], cfg.reference_arm])
            if reference is None
            else np.asarray(reference, dtype=np.float64)
        )
        self._bounds[ik_step.LOWER] = self.lower
        self._bounds[ik_step.UPPER] = self.upper
        self._bounds[ik_step.Q_REF] = q_ref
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
