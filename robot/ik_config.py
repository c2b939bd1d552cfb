"""Parameters, result and seeds of the whole-body IK (``robot.ik.WholeBodyIK``).

Units: metres and radians; whole-body configurations are (8,) in ``robot.hsr.WHOLE_BODY_JOINTS``
order (base x, y, yaw, then the five arm joints).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from robot.hsr import ARM_JOINTS, NEUTRAL, WHOLE_BODY_JOINTS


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
        polish_iterations: most states within tolerance a seed steps through while the
            posture's steps in the pose's null space settle the redundancy.
        settle_step: a state within tolerance reached by a step of at most this (metres or
            radians a joint) ends the seed: the redundancy has settled.
        refine_iterations: steps without the posture cost from the seed's solution, which take
            its pose error to micrometres or below.
        orientation_cost: weight of one radian of rotation error, in metres of position error
            (position cost 1).
        frame_damping: Levenberg-Marquardt damping (unitless), times the squared weighted pose
            error: keeps the steps towards an unreachable target bounded.
        limit_gain: fraction of the distance to a joint limit one step may cover (the base's
            travel is a box the step may reach).
        posture_cost: scale of the posture costs, ``posture_cost * sqrt(posture_weights)``
            per joint (per metre or radian from the reference), small against the pose's.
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
    polish_iterations: int = 4
    settle_step: float = 1e-3
    refine_iterations: int = 2
    orientation_cost: float = 0.2
    frame_damping: float = 1.0
    limit_gain: float = 0.95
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


def reach_seeds(q_start: np.ndarray, T_target: np.ndarray) -> list[np.ndarray]:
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
