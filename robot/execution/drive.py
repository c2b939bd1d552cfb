"""Driving a trial: position actuators along joint paths, the hand shut, every step watched."""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence

import mujoco
import numpy as np

from robot.execution.config import JOINT_SPEEDS, TrialAbort
from robot.hsr import HAND_ACTUATOR


def _smoothstep(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


class Driver:
    """The driving of a trial, mixed into it: stepping the simulation while the actuators follow
    targets, and aborting it (TrialAbort) on instability, a push or a touch of the table."""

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
