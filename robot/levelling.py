"""Levelling transferred top grasps to the table's normal (docs/design.md section 4).

A transferred grasp inherits its experience's orientation plus the transfer's error, and a stored
success is the next transfer's experience, so a top grasp's tilt from vertical creeps by a few
degrees a success (incremental learning: 22 degrees inherited, 28-36 reached). A grasp whose
approach lies within ``max_tilt`` of the table's downward normal is therefore turned to approach
exactly along it, about the point midway between its fingertips (which keeps where the pads
close, and their height above the table), its closing axis the old one's projection on the table.
Grasps tilted farther (side grasps, rim pinches) are deliberate and left as they are.

Frames and units: camera frame (OpenCV), metres; poses (4, 4) ``T_cam_grasp`` in the gripper
convention of docs/design.md section 2 (z approach, x closing, y = z cross x); the table plane
``(a, b, c, d)`` of :mod:`robot.segmentation` (unit normal towards the camera, i.e. up).
"""

from __future__ import annotations

import numpy as np

from render.objects.grasps import FINGER_PAD

# Degrees: halfway between the two groups the paper protocol produces (docs/results.md,
# "Incremental learning"). Near vertical: the antipodal baseline's held top grasps (105 trials)
# within 13 degrees, DGCM-Net's first top grasp of tape 7 at 22 (its chain of stored successes then
# crept to 32). Deliberate: the baseline's bowl rim pinches at 39-64 (all held), DGCM-Net's
# pitcher grasps at 52-76, side grasps at 90. 30 leaves 8 degrees of margin to either.
MAX_TILT_DEG = 30.0


def tilt_from_vertical(T_cam_grasp: np.ndarray, plane: np.ndarray) -> float:
    """Angle in radians between a grasp's approach (z) and the table's downward normal.

    Args:
        T_cam_grasp: (4, 4) grasp pose, camera frame. plane: (4,) table plane, unit normal up.
    """
    down = -_unit_normal(plane)
    return float(np.arccos(np.clip(T_cam_grasp[:3, 2] @ down, -1.0, 1.0)))


def levelled(
    T_cam_grasp: np.ndarray,
    plane: np.ndarray,
    max_tilt_rad: float = np.deg2rad(MAX_TILT_DEG),
    tip_reach: float = FINGER_PAD,
) -> np.ndarray:
    """(4, 4) the grasp turned to approach along the table's downward normal, or a copy of it
    unchanged when its tilt exceeds ``max_tilt_rad`` (radians, below pi / 2).

    The turn keeps the fingertips' midpoint (``tip_reach`` metres beyond the origin along the
    approach) fixed and makes the new closing axis the old one's projection on the table plane
    (normalised); y = z cross x as always.

    Raises:
        ValueError: ``max_tilt_rad`` not in [0, pi / 2) (a closing axis may then be vertical, with
            no projection on the table), or a plane whose normal is zero.
    """
    if not 0.0 <= max_tilt_rad < np.pi / 2:
        raise ValueError(
            f"max_tilt_rad must lie in [0, pi/2) radians, got {max_tilt_rad}: beyond it a "
            "grasp's closing axis may be vertical and has no direction on the table"
        )
    T = np.array(T_cam_grasp, dtype=np.float64)
    if tilt_from_vertical(T, plane) > max_tilt_rad:
        return T
    up = _unit_normal(plane)
    closing = T[:3, 0] - (T[:3, 0] @ up) * up
    closing /= np.linalg.norm(closing)
    approach = -up
    tips = T[:3, 3] + tip_reach * T[:3, 2]
    out = np.eye(4)
    out[:3, 0], out[:3, 1], out[:3, 2] = closing, np.cross(approach, closing), approach
    out[:3, 3] = tips - tip_reach * approach
    return out


def _unit_normal(plane: np.ndarray) -> np.ndarray:
    """(3,) the plane's normal scaled to unit length."""
    normal = np.asarray(plane, dtype=np.float64)[:3]
    length = float(np.linalg.norm(normal))
    if length == 0.0:
        raise ValueError("the table plane's normal (a, b, c) is zero: give a fitted plane")
    return normal / length
