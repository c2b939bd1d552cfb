"""An HSR-like mobile manipulator (Toyota HSR, DESIGN.md section 6) built with ``mujoco.MjSpec``.

Layering follows robot <- scene: ``add_hsr(spec, base_pose)`` adds the robot to a spec that the
scene owns (floor, table, object, options), and ``HSR(model)`` resolves the robot's ids in the
compiled model once.

Kinematic tree (parent -> child offsets in metres, as the public hsrb4s URDF; DESIGN.md 6)::

    world
      base_link            odom_x (slide x), odom_y (slide y), odom_t (hinge z): world-frame odometry
        torso_lift_link    (0, 0, 0.752)   torso_lift_joint  slide z, 0..0.345, = arm_lift / 2
          head_pan_link    (0, 0, 0)       head_pan_joint    hinge z
            head_tilt_link (0.02, 0, 0)    head_tilt_joint   hinge -y (negative looks down)
              camera head_rgbd_sensor at (-0.080, 0.022, 0.215), optical axis = link +x
        arm_lift_link      (0, 0, 0.340)   arm_lift_joint    slide z, 0..0.69
          arm_flex_link    (0.141, 0.078, 0)  arm_flex_joint hinge -y, -2.62..0 (negative = forward)
            arm_roll_link  (0.005, 0, 0.345)  arm_roll_joint hinge z, -1.92..3.67
              wrist_flex_link (0, 0, 0)    wrist_flex_joint  hinge -y, -1.75..1.22
                wrist_roll_link (0, 0, 0)  wrist_roll_joint  hinge z, -1.92..3.67
                  hand_palm_link (0.012, 0, 0.1405), rotated pi about z
                    hand_l_proximal_link  hand_l_proximal_joint slide +x, 0..0.0675
                    hand_r_proximal_link  hand_r_proximal_joint slide -x, 0..0.0675
                    site grasp_site at (0, 0, GRASP_SITE_DEPTH)

The palm frame *is* the gripper frame orientation of DESIGN.md section 2: z = approach (out of the
palm, along the wrist axis), x = closing direction (the fingers slide along it), y = z cross x.
``grasp_site`` sits between the finger pads, so a grasp pose ``T_world_grasp`` is directly a
target pose of the site. The opening between the pads' inner faces is ``q_l + q_r`` (a fixed
tendon ``hand_motor``, driven by the force-limited position actuator ``hand_motor_joint`` whose
control is the target opening in metres); an equality keeps the fingers symmetric.

Control: every joint but the torso (coupled to the arm lift by a joint equality) and the fingers
(coupled by the tendon) has a position actuator of the same name, with stiffness of order 1e3 and
critical damping; motor armature stands in for the geared rotors. Robot links carry gravity
compensation (the real robot's controllers compensate their own weight; objects in the hand are
not compensated). Collision geometry is boxes, capsules and cylinders; the robot does not collide
with itself (``ROBOT_CONTYPE`` / ``ROBOT_CONAFFINITY``), only with scene geoms that use
``ENV_CONTYPE`` / ``ENV_CONAFFINITY``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np

# ------------------------------------------------------------------------------------ constants

# Collision bit masks: robot geoms touch scene geoms, never each other.
ROBOT_CONTYPE = 2
ROBOT_CONAFFINITY = 1
ENV_CONTYPE = 1
ENV_CONAFFINITY = 1 | 2

BASE_JOINTS = ("odom_x", "odom_y", "odom_t")
ARM_JOINTS = (
    "arm_lift_joint",
    "arm_flex_joint",
    "arm_roll_joint",
    "wrist_flex_joint",
    "wrist_roll_joint",
)
HEAD_JOINTS = ("head_pan_joint", "head_tilt_joint")
TORSO_JOINT = "torso_lift_joint"
FINGER_JOINTS = ("hand_l_proximal_joint", "hand_r_proximal_joint")
HAND_ACTUATOR = "hand_motor_joint"
HAND_TENDON = "hand_motor"
#: Joints that whole-body IK moves, in this order (base first).
WHOLE_BODY_JOINTS = BASE_JOINTS + ARM_JOINTS

#: Joint ranges (radians or metres) of the real robot (DESIGN.md 6; head from the public URDF).
JOINT_RANGES: dict[str, tuple[float, float]] = {
    TORSO_JOINT: (0.0, 0.345),
    "arm_lift_joint": (0.0, 0.69),
    "arm_flex_joint": (-2.62, 0.0),
    "arm_roll_joint": (-1.92, 3.67),
    "wrist_flex_joint": (-1.75, 1.22),
    "wrist_roll_joint": (-1.92, 3.67),
    "head_pan_joint": (-3.84, 1.75),
    "head_tilt_joint": (-1.57, 0.52),
}

#: Head camera intrinsics (Xtion, 640 x 480), pixels.
HEAD_CAMERA_K = np.array(
    [[538.391, 0.0, 315.307], [0.0, 538.085, 233.048], [0.0, 0.0, 1.0]], dtype=np.float64
)
HEAD_CAMERA_SIZE = (640, 480)  # (width, height)
#: MuJoCo camera frame -> OpenCV camera frame (flip y and z).
MJ_TO_CV = np.diag([1.0, -1.0, -1.0])


BASE_RADIUS = 0.22  # metres, the base's (near-)cylinder
BASE_HEIGHT = 0.155  # metres, the top of the base above the floor
MAX_OPENING = 0.135  # metres between the finger pads' inner faces, fully open
FINGER_TRAVEL = MAX_OPENING / 2  # metres each finger slides
GRASP_FORCE = 15.0  # newtons: most squeezing force of each finger (actuator force limit)
GRASP_SITE_DEPTH = 0.08  # metres from the palm face to grasp_site along the approach
PAD_HALF = (0.004, 0.01, 0.02)  # finger pad box half sizes (x thickness, y width, z length)
PAD_REACH = 0.01  # metres the pads reach beyond grasp_site along the approach

#: Neutral posture (DESIGN.md 6): arm up, hand level pointing to the robot's left.
NEUTRAL: dict[str, float] = {
    "arm_lift_joint": 0.0,
    "arm_flex_joint": 0.0,
    "arm_roll_joint": math.pi / 2,
    "wrist_flex_joint": -math.pi / 2,
    "wrist_roll_joint": 0.0,
    "head_pan_joint": 0.0,
    "head_tilt_joint": -0.675,
}
NEUTRAL_OPENING = 0.02  # metres, hand nearly closed in the neutral posture

# Link masses (kg), DESIGN.md 6.
MASS = {
    "base_link": 21.0,
    "torso_lift_link": 3.4,
    "head_pan_link": 0.6,
    "head_tilt_link": 2.1,
    "arm_lift_link": 1.3,
    "arm_flex_link": 1.3,
    "arm_roll_link": 0.25,
    "wrist_flex_link": 0.7,
    "wrist_roll_link": 0.7,
    "hand_palm_link": 0.15,
    "finger": 0.07,
}


@dataclass(frozen=True)
class ActuatorGains:
    """Position actuator of one joint: stiffness ``kp`` (N/m or N m/rad), damping ratio,
    force limit (N or N m), and the joint's motor armature (kg or kg m^2)."""

    kp: float
    force: float
    armature: float
    dampratio: float = 1.0


GAINS: dict[str, ActuatorGains] = {
    "odom_x": ActuatorGains(kp=1.0e4, force=800.0, armature=0.0),
    "odom_y": ActuatorGains(kp=1.0e4, force=800.0, armature=0.0),
    "odom_t": ActuatorGains(kp=3.0e3, force=300.0, armature=0.5),
    "arm_lift_joint": ActuatorGains(kp=1.0e4, force=600.0, armature=2.0),
    "arm_flex_joint": ActuatorGains(kp=1.5e3, force=150.0, armature=0.5),
    "arm_roll_joint": ActuatorGains(kp=1.0e3, force=60.0, armature=0.1),
    "wrist_flex_joint": ActuatorGains(kp=1.0e3, force=60.0, armature=0.1),
    "wrist_roll_joint": ActuatorGains(kp=5.0e2, force=30.0, armature=0.05),
    "head_pan_joint": ActuatorGains(kp=2.0e2, force=30.0, armature=0.05),
    "head_tilt_joint": ActuatorGains(kp=2.0e2, force=30.0, armature=0.05),
}
HAND_KP = 1.0e3  # N/m on the opening
HAND_KV = 150.0  # N s/m on the opening: closing speed about 0.2 m/s at the force limit

_GREY = (0.75, 0.75, 0.78, 1.0)
_DARK = (0.15, 0.15, 0.17, 1.0)
_PAD = (0.85, 0.35, 0.2, 1.0)


# ------------------------------------------------------------------------------------ building


@dataclass(frozen=True)
class HSRLayout:
    """What ``add_hsr`` put into a spec, by name: enough to find everything after compiling.

    Attributes:
        home: joint name -> home position (base from ``base_pose``, arm and head neutral).
        home_opening: hand opening at home, metres.
        camera, grasp_site: names of the head camera and the gripper-frame site.
        hand_bodies: bodies whose geoms are "the hand" for collision checks.
        pad_geoms: (left, right) finger pad geoms.
        joints: every robot joint.
    """

    home: dict[str, float]
    home_opening: float = NEUTRAL_OPENING
    camera: str = "head_rgbd_sensor"
    grasp_site: str = "grasp_site"
    hand_bodies: tuple[str, ...] = (
        "wrist_roll_link",
        "hand_palm_link",
        "hand_l_proximal_link",
        "hand_r_proximal_link",
    )
    pad_geoms: tuple[str, str] = ("hand_l_finger_pad", "hand_r_finger_pad")
    joints: tuple[str, ...] = (
        BASE_JOINTS + (TORSO_JOINT,) + ARM_JOINTS + HEAD_JOINTS + FINGER_JOINTS
    )


def _geom(body: mujoco.MjsBody, name: str | None = None, **kw: object) -> mujoco.MjsGeom:
    """A robot collision geom (no self-collision) with the given attributes."""
    geom = body.add_geom(**kw)
    if name:
        geom.name = name
    geom.contype = ROBOT_CONTYPE
    geom.conaffinity = ROBOT_CONAFFINITY
    return geom


def _joint(
    body: mujoco.MjsBody,
    name: str,
    kind: mujoco.mjtJoint,
    axis: Sequence[float],
    armature: float = 0.0,
    damping: float = 0.0,
) -> mujoco.MjsJoint:
    """A joint with the real robot's range (``JOINT_RANGES``; unlimited if absent there)."""
    joint = body.add_joint(name=name, type=kind, axis=list(axis))
    if name in JOINT_RANGES:
        # The spec reads hinge ranges in degrees when its compiler says so; ours are radians.
        deg = kind == mujoco.mjtJoint.mjJNT_HINGE and body.compiler.degree
        joint.range = [math.degrees(v) if deg else v for v in JOINT_RANGES[name]]
        joint.limited = mujoco.mjtLimited.mjLIMITED_TRUE
    else:
        joint.limited = mujoco.mjtLimited.mjLIMITED_FALSE
    joint.armature = armature
    joint.damping = [damping, 0.0, 0.0]
    return joint


def _position_actuator(spec: mujoco.MjSpec, joint: str) -> None:
    """A force-limited, critically damped position actuator named after ``joint`` (``GAINS``)."""
    gains = GAINS[joint]
    act = spec.add_actuator(name=joint, target=joint, trntype=mujoco.mjtTrn.mjTRN_JOINT)
    act.set_to_position(kp=gains.kp, dampratio=gains.dampratio)
    act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    act.forcerange = [-gains.force, gains.force]
    if joint in JOINT_RANGES:
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.ctrlrange = list(JOINT_RANGES[joint])
    else:
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE


def _add_finger(palm: mujoco.MjsBody, side: str, sign: float) -> None:
    """One finger sliding along palm ``sign * x``; its pad's inner face at x = sign * q."""
    finger = palm.add_body(name=f"hand_{side}_proximal_link", pos=[0.0, 0.0, 0.0])
    finger.gravcomp = 1.0
    _joint(
        finger,
        f"hand_{side}_proximal_joint",
        mujoco.mjtJoint.mjJNT_SLIDE,
        (sign, 0.0, 0.0),
        armature=0.05,
        damping=2.0,
    )
    j = finger.joints[0]
    j.range = [0.0, FINGER_TRAVEL]
    j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
    j.solref_limit = [0.004, 1.0]  # stiff end stop: a closed hand reads a gap of about 0
    pad_z = GRASP_SITE_DEPTH + PAD_REACH - PAD_HALF[2]
    pad = _geom(
        finger,
        f"hand_{side}_finger_pad",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=list(PAD_HALF),
        pos=[sign * PAD_HALF[0], 0.0, pad_z],
        rgba=_PAD,
        mass=0.03,
    )
    pad.condim = 4
    pad.friction = [1.0, 0.01, 0.0001]
    link_half = (0.005, PAD_HALF[1], 0.5 * (GRASP_SITE_DEPTH + PAD_REACH))
    _geom(
        finger,
        f"hand_{side}_finger_link",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=list(link_half),
        pos=[sign * (2 * PAD_HALF[0] + link_half[0]), 0.0, link_half[2]],
        rgba=_DARK,
        mass=MASS["finger"] - 0.03,
    )


def add_hsr(
    spec: mujoco.MjSpec, base_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
) -> HSRLayout:
    """Add the HSR-like robot to ``spec``'s world body; return its layout (names, home posture).

    Args:
        spec: the scene's spec; the robot adds bodies, a camera, a site, a tendon, equalities and
            actuators, and needs nothing else from it.
        base_pose: home base pose (x, y, yaw) in the world frame, metres and radians: the
            odometry joints' home values (the base body sits at the world origin at zero odometry).
    """
    world = spec.worldbody
    slide, hinge = mujoco.mjtJoint.mjJNT_SLIDE, mujoco.mjtJoint.mjJNT_HINGE
    box, cyl, cap = (
        mujoco.mjtGeom.mjGEOM_BOX,
        mujoco.mjtGeom.mjGEOM_CYLINDER,
        mujoco.mjtGeom.mjGEOM_CAPSULE,
    )

    # Base: near-cylinder r 0.22 with its top at 0.155, and the fixed column the torso rises from.
    base = world.add_body(name="base_link", pos=[0.0, 0.0, 0.0])
    for name, axis, kind in (
        ("odom_x", (1, 0, 0), slide),
        ("odom_y", (0, 1, 0), slide),
        ("odom_t", (0, 0, 1), hinge),
    ):
        _joint(base, name, kind, axis, armature=GAINS[name].armature)
    column_mass = 2.0
    _geom(
        base,
        "base",
        type=cyl,
        size=[BASE_RADIUS, 0.5 * (BASE_HEIGHT - 0.015)],
        pos=[0, 0, 0.5 * (BASE_HEIGHT + 0.015)],
        rgba=_GREY,
        mass=MASS["base_link"] - column_mass,
    )
    _geom(
        base,
        "base_column",
        type=box,
        size=[0.09, 0.09, 0.295],
        pos=[-0.02, 0.0, 0.45],
        rgba=_DARK,
        mass=column_mass,
    )

    torso = base.add_body(name="torso_lift_link", pos=[0.0, 0.0, 0.752])
    torso.gravcomp = 1.0
    _joint(torso, TORSO_JOINT, slide, (0, 0, 1), armature=1.0, damping=50.0)
    _geom(
        torso,
        "torso",
        type=box,
        size=[0.08, 0.08, 0.02],
        pos=[-0.02, 0, -0.02],
        rgba=_GREY,
        mass=MASS["torso_lift_link"] - 1.0,
    )
    _geom(
        torso,
        "torso_inner",
        type=box,
        size=[0.07, 0.07, 0.17],
        pos=[-0.02, 0, -0.19],
        rgba=_GREY,
        mass=1.0,
    )

    pan = torso.add_body(name="head_pan_link", pos=[0.0, 0.0, 0.0])
    pan.gravcomp = 1.0
    _joint(pan, "head_pan_joint", hinge, (0, 0, 1), armature=GAINS["head_pan_joint"].armature)
    _geom(
        pan,
        "head_pan",
        type=cyl,
        size=[0.04, 0.015],
        pos=[0, 0, 0.015],
        rgba=_DARK,
        mass=MASS["head_pan_link"],
    )

    tilt = pan.add_body(name="head_tilt_link", pos=[0.02, 0.0, 0.0])
    tilt.gravcomp = 1.0
    _joint(tilt, "head_tilt_joint", hinge, (0, -1, 0), armature=GAINS["head_tilt_joint"].armature)
    # The head stays behind the camera's image plane, so the camera never sees it.
    _geom(
        tilt,
        "head",
        type=box,
        size=[0.06, 0.1, 0.11],
        pos=[-0.145, 0, 0.15],
        rgba=_GREY,
        mass=MASS["head_tilt_link"] - 0.2,
    )
    _geom(
        tilt,
        "head_neck",
        type=box,
        size=[0.05, 0.05, 0.03],
        pos=[-0.07, 0, 0.03],
        rgba=_DARK,
        mass=0.2,
    )
    # OpenCV camera: x right = -y_link, y down = -z_link, optical axis (+z_cv) = +x_link; in
    # MuJoCo's camera frame (looking along -z, y up) that is xyaxes = (0 -1 0), (0 0 1).
    fx, fy, cx, cy = (
        HEAD_CAMERA_K[0, 0],
        HEAD_CAMERA_K[1, 1],
        HEAD_CAMERA_K[0, 2],
        HEAD_CAMERA_K[1, 2],
    )
    w, h = HEAD_CAMERA_SIZE
    cam = tilt.add_camera(
        name="head_rgbd_sensor",
        pos=[-0.080, 0.022, 0.215],
        resolution=[w, h],
        sensor_size=[w, h],
        focal_pixel=[fx, fy],
        principal_pixel=[w / 2 - cx, h / 2 - cy],
    )
    cam.alt.type = mujoco.mjtOrientation.mjORIENTATION_XYAXES
    cam.alt.xyaxes = [0.0, -1.0, 0.0, 0.0, 0.0, 1.0]

    # Arm.
    lift = base.add_body(name="arm_lift_link", pos=[0.0, 0.0, 0.340])
    lift.gravcomp = 1.0
    _joint(lift, "arm_lift_joint", slide, (0, 0, 1), armature=GAINS["arm_lift_joint"].armature)
    _geom(
        lift,
        "arm_lift",
        type=box,
        size=[0.04, 0.06, 0.07],
        pos=[0.105, 0.04, 0.0],
        rgba=_GREY,
        mass=MASS["arm_lift_link"],
    )

    flex = lift.add_body(name="arm_flex_link", pos=[0.141, 0.078, 0.0])
    flex.gravcomp = 1.0
    _joint(flex, "arm_flex_joint", hinge, (0, -1, 0), armature=GAINS["arm_flex_joint"].armature)
    shoulder = _geom(flex, "arm_shoulder", type=cyl, size=[0.045, 0.04], rgba=_DARK, mass=0.3)
    # Cylinders lie along their z: turn the shoulder's (and the wrist's) onto the hinge axis.
    shoulder.alt.type = mujoco.mjtOrientation.mjORIENTATION_EULER
    shoulder.alt.euler = [90.0 if spec.compiler.degree else math.pi / 2, 0.0, 0.0]
    _geom(
        flex,
        "arm_flex",
        type=cap,
        size=[0.035, 0.0],
        fromto=[0, 0, 0.03, 0.005, 0, 0.31],
        rgba=_GREY,
        mass=MASS["arm_flex_link"] - 0.3,
    )

    roll = flex.add_body(name="arm_roll_link", pos=[0.005, 0.0, 0.345])
    roll.gravcomp = 1.0
    _joint(roll, "arm_roll_joint", hinge, (0, 0, 1), armature=GAINS["arm_roll_joint"].armature)
    _geom(
        roll,
        "arm_roll",
        type=cyl,
        size=[0.035, 0.02],
        pos=[0, 0, -0.02],
        rgba=_DARK,
        mass=MASS["arm_roll_link"],
    )

    wflex = roll.add_body(name="wrist_flex_link", pos=[0.0, 0.0, 0.0])
    wflex.gravcomp = 1.0
    _joint(
        wflex, "wrist_flex_joint", hinge, (0, -1, 0), armature=GAINS["wrist_flex_joint"].armature
    )
    wrist_housing = _geom(
        wflex, "wrist_flex", type=cyl, size=[0.03, 0.035], rgba=_DARK, mass=MASS["wrist_flex_link"]
    )
    wrist_housing.alt.type = mujoco.mjtOrientation.mjORIENTATION_EULER
    wrist_housing.alt.euler = [90.0 if spec.compiler.degree else math.pi / 2, 0.0, 0.0]

    wroll = wflex.add_body(name="wrist_roll_link", pos=[0.0, 0.0, 0.0])
    wroll.gravcomp = 1.0
    _joint(wroll, "wrist_roll_joint", hinge, (0, 0, 1), armature=GAINS["wrist_roll_joint"].armature)
    _geom(
        wroll,
        "wrist_roll",
        type=cap,
        size=[0.028, 0.0],
        fromto=[0, 0, 0.035, 0.012, 0, 0.105],
        rgba=_GREY,
        mass=MASS["wrist_roll_link"],
    )

    palm = wroll.add_body(
        name="hand_palm_link", pos=[0.012, 0.0, 0.1405], quat=[0.0, 0.0, 0.0, 1.0]
    )
    palm.gravcomp = 1.0
    _geom(
        palm,
        "hand_palm",
        type=box,
        size=[FINGER_TRAVEL + 2 * PAD_HALF[0] + 0.012, 0.03, 0.0125],
        pos=[0.0, 0.0, -0.0125],
        rgba=_DARK,
        mass=MASS["hand_palm_link"],
    )
    palm.add_site(
        name="grasp_site",
        pos=[0.0, 0.0, GRASP_SITE_DEPTH],
        size=[0.005, 0.0, 0.0],
        rgba=(0, 1, 0, 0.5),
        group=4,
    )
    _add_finger(palm, "l", +1.0)
    _add_finger(palm, "r", -1.0)

    # Hand transmission: opening = q_l + q_r, fingers symmetric.
    tendon = spec.add_tendon(name=HAND_TENDON)
    tendon.wrap_joint(FINGER_JOINTS[0], 1.0)
    tendon.wrap_joint(FINGER_JOINTS[1], 1.0)
    spec.add_equality(
        name="hand_symmetry",
        type=mujoco.mjtEq.mjEQ_JOINT,
        objtype=mujoco.mjtObj.mjOBJ_JOINT,
        name1=FINGER_JOINTS[1],
        name2=FINGER_JOINTS[0],
        data=[0.0, 1.0, 0.0, 0.0, 0.0] + [0.0] * 7,
    )
    # Torso rises at half the arm lift: q_torso = 0.5 q_lift.
    spec.add_equality(
        name="torso_coupling",
        type=mujoco.mjtEq.mjEQ_JOINT,
        objtype=mujoco.mjtObj.mjOBJ_JOINT,
        name1=TORSO_JOINT,
        name2="arm_lift_joint",
        data=[0.0, 0.5, 0.0, 0.0, 0.0] + [0.0] * 7,
    )

    for joint in BASE_JOINTS + ARM_JOINTS + HEAD_JOINTS:
        _position_actuator(spec, joint)
    hand = spec.add_actuator(
        name=HAND_ACTUATOR, target=HAND_TENDON, trntype=mujoco.mjtTrn.mjTRN_TENDON
    )
    hand.set_to_position(kp=HAND_KP, kv=HAND_KV)
    hand.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    hand.ctrlrange = [-0.03, MAX_OPENING]
    hand.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
    hand.forcerange = [-GRASP_FORCE, GRASP_FORCE]

    home = {**NEUTRAL, TORSO_JOINT: 0.5 * NEUTRAL["arm_lift_joint"]}
    home.update(zip(BASE_JOINTS, (float(v) for v in base_pose), strict=True))
    return HSRLayout(home=home)


# ------------------------------------------------------------------------------------ handles


class HSR:
    """The robot's ids in a compiled model, looked up once, and small helpers on them.

    Attributes (all ids into ``model``):
        joint_id, qpos_adr, dof_adr: joint name -> id / qpos address / dof address.
        actuator_id: actuator name (= joint name, or ``HAND_ACTUATOR``) -> id.
        wb_qpos_adr, wb_dof_adr: (8,) int arrays for ``WHOLE_BODY_JOINTS``.
        wb_lower, wb_upper: (8,) float arrays of their limits (+-inf for the base).
        site_id, camera_id, tendon_id: grasp_site, head camera, hand tendon.
        hand_geom_ids: geoms of the wrist roll link, the palm and the fingers.
        robot_geom_ids: every geom of the robot.
        pad_geom_ids: (left, right) finger pad geoms.
    """

    def __init__(self, model: mujoco.MjModel, layout: HSRLayout) -> None:
        self.model = model
        self.layout = layout
        jid = lambda n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, n)  # noqa: E731
        self.joint_id = {name: _require(jid(name), "joint", name) for name in layout.joints}
        self.qpos_adr = {n: int(model.jnt_qposadr[j]) for n, j in self.joint_id.items()}
        self.dof_adr = {n: int(model.jnt_dofadr[j]) for n, j in self.joint_id.items()}
        names = BASE_JOINTS + ARM_JOINTS + HEAD_JOINTS + (HAND_ACTUATOR,)
        self.actuator_id = {
            n: _require(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, n), "actuator", n)
            for n in names
        }
        self.wb_qpos_adr = np.array([self.qpos_adr[n] for n in WHOLE_BODY_JOINTS])
        self.wb_dof_adr = np.array([self.dof_adr[n] for n in WHOLE_BODY_JOINTS])
        lower, upper = [], []
        for n in WHOLE_BODY_JOINTS:
            j = self.joint_id[n]
            limited = bool(model.jnt_limited[j])
            lower.append(model.jnt_range[j, 0] if limited else -np.inf)
            upper.append(model.jnt_range[j, 1] if limited else np.inf)
        self.wb_lower, self.wb_upper = np.array(lower), np.array(upper)
        self.site_id = _require(
            mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, layout.grasp_site),
            "site",
            layout.grasp_site,
        )
        self.camera_id = _require(
            mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, layout.camera),
            "camera",
            layout.camera,
        )
        self.tendon_id = _require(
            mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_TENDON, HAND_TENDON), "tendon", HAND_TENDON
        )
        hand_bodies = {
            _require(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, b), "body", b)
            for b in layout.hand_bodies
        }
        base = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "base_link")
        robot_bodies = {b for b in range(model.nbody) if _is_descendant(model, b, base)}
        self.hand_geom_ids = np.array(
            [g for g in range(model.ngeom) if model.geom_bodyid[g] in hand_bodies], dtype=np.int64
        )
        self.robot_geom_ids = np.array(
            [g for g in range(model.ngeom) if model.geom_bodyid[g] in robot_bodies], dtype=np.int64
        )
        self.pad_geom_ids = tuple(
            _require(mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, g), "geom", g)
            for g in layout.pad_geoms
        )

    # -- postures ------------------------------------------------------------------------------
    def home_qpos(self, qpos: np.ndarray) -> np.ndarray:
        """Copy of the (nq,) ``qpos`` with the robot's joints at home (fingers at home opening)."""
        out = np.array(qpos, dtype=np.float64, copy=True)
        for name, value in self.layout.home.items():
            out[self.qpos_adr[name]] = value
        for name in FINGER_JOINTS:
            out[self.qpos_adr[name]] = 0.5 * self.layout.home_opening
        return out

    def home_ctrl(self) -> np.ndarray:
        """(nu,) controls that hold the home posture."""
        ctrl = np.zeros(self.model.nu)
        for name in BASE_JOINTS + ARM_JOINTS + HEAD_JOINTS:
            ctrl[self.actuator_id[name]] = self.layout.home[name]
        ctrl[self.actuator_id[HAND_ACTUATOR]] = self.layout.home_opening
        return ctrl

    def whole_body_q(self, qpos: np.ndarray) -> np.ndarray:
        """(8,) values of ``WHOLE_BODY_JOINTS`` in a (nq,) ``qpos``."""
        return np.asarray(qpos)[self.wb_qpos_adr].copy()

    def with_whole_body_q(
        self, qpos: np.ndarray, q: np.ndarray, opening: float | None = None
    ) -> np.ndarray:
        """Copy of (nq,) ``qpos`` with the (8,) whole-body joints set to ``q``, the torso at half
        the arm lift, and, if given, the fingers at ``opening`` metres."""
        out = np.array(qpos, dtype=np.float64, copy=True)
        out[self.wb_qpos_adr] = q
        out[self.qpos_adr[TORSO_JOINT]] = 0.5 * out[self.qpos_adr["arm_lift_joint"]]
        if opening is not None:
            half = float(np.clip(0.5 * opening, 0.0, FINGER_TRAVEL))
            for name in FINGER_JOINTS:
                out[self.qpos_adr[name]] = half
        return out

    def set_whole_body_ctrl(self, ctrl: np.ndarray, q: np.ndarray) -> None:
        """Write (8,) whole-body joint targets ``q`` into the (nu,) ``ctrl`` in place."""
        for name, value in zip(WHOLE_BODY_JOINTS, q, strict=True):
            ctrl[self.actuator_id[name]] = value

    # -- hand ----------------------------------------------------------------------------------
    def finger_gap(self, data: mujoco.MjData) -> float:
        """Distance in metres between the finger pads' inner faces along the closing axis."""
        left, right = self.pad_geom_ids
        palm_x = data.site_xmat[self.site_id].reshape(3, 3)[:, 0]
        centres = float((data.geom_xpos[left] - data.geom_xpos[right]) @ palm_x)
        return centres - 2.0 * PAD_HALF[0]

    def T_world_site(self, data: mujoco.MjData) -> np.ndarray:
        """(4, 4) pose of grasp_site (the gripper frame) in the world frame."""
        return _pose(data.site_xpos[self.site_id], data.site_xmat[self.site_id])

    def T_world_camera(self, data: mujoco.MjData) -> np.ndarray:
        """(4, 4) pose of the head camera's OpenCV frame (x right, y down, z forward) in world
        (needs ``mj_camlight`` after the kinematics)."""
        T = _pose(data.cam_xpos[self.camera_id], data.cam_xmat[self.camera_id])
        T[:3, :3] = T[:3, :3] @ MJ_TO_CV
        return T


def _pose(pos: np.ndarray, xmat: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(xmat).reshape(3, 3)
    T[:3, 3] = pos
    return T


def _require(idx: int, kind: str, name: str) -> int:
    if idx < 0:
        raise KeyError(f"the model has no {kind} named {name!r}: was it built with add_hsr?")
    return int(idx)


def _is_descendant(model: mujoco.MjModel, body: int, ancestor: int) -> bool:
    while body > 0:
        if body == ancestor:
            return True
        body = int(model.body_parentid[body])
    return body == ancestor
