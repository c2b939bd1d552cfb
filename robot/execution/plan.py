"""Planning a trial: whole-body IK for the grasp, its approach line and pre-grasp, checked clear."""

from __future__ import annotations

import math

import numpy as np

from robot.execution.config import JOINT_SPEEDS, TrialAbort
from robot.execution.contacts import robot_contacts


def _translate_along_z(T: np.ndarray, distance: float) -> np.ndarray:
    """Copy of pose ``T`` moved ``distance`` along its own z axis."""
    out = T.copy()
    out[:3, 3] = T[:3, 3] + distance * T[:3, 2]
    return out


def _flip_about_z(T: np.ndarray) -> np.ndarray:
    """Pose ``T`` turned by pi about its z axis (the parallel gripper's symmetry)."""
    return T @ np.diag([-1.0, -1.0, 1.0, 1.0])


class Planner:
    """The planning of a trial (:meth:`plan`), mixed into it; the trial holds ``scene``, ``cfg``,
    ``ik``, ``data`` and ``hsr``."""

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
