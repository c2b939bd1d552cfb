"""A trial's parameters (:class:`ExecutionConfig`), its result and its early end (TrialAbort)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from robot.hsr import MAX_OPENING, WHOLE_BODY_JOINTS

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
