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

from robot.execution.config import JOINT_SPEEDS, ExecutionConfig, GraspOutcome, TrialAbort
from robot.execution.contacts import fingers_touching, hand_collides, robot_contacts
from robot.execution.judge import check_grasp, execute_grasp

__all__ = [
    "JOINT_SPEEDS",
    "ExecutionConfig",
    "GraspOutcome",
    "TrialAbort",
    "check_grasp",
    "execute_grasp",
    "fingers_touching",
    "hand_collides",
    "robot_contacts",
]
