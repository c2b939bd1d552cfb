"""Your own grasp method in the simulated trials: an example, a top-down grasp at the centroid.

    python evaluate.py trials --config configs/trials/smoke.py \\
        --method examples/own_method.py:own_method --out runs/own-method

The trials call ``own_method`` with keyword arguments and take its grasps best first; records and
tables name the method ``own_method`` (the function's name). docs/design.md section 6,
"Plugging in your own method", states the interface; in short:

- ``depth`` (H, W) float32 metres (0: no return), ``K`` (3, 3) pixels, OpenCV camera frame
  (x right, y down, z forward);
- ``masks``: a list of (H, W) bool segmentations, one for each object to grasp (the trials give
  one, the target's);
- ``T_world_camera`` (4, 4): the camera frame in the world, metres, world z up;
- ``rng``: a ``numpy.random.Generator`` seeded by the trial (for any random choice);
- returns a list of ``{"T_cam_grasp": (4, 4), "width": metres}``, best first, in the camera frame:
  origin between the fingertips (the pads reach 1 cm beyond it), z the approach, x the closing
  direction (finger to finger), width the opening.

This file imports nothing of the project, so it can be copied and changed anywhere.
"""

from __future__ import annotations

import numpy as np

MARGIN_M = 0.01  # opening beyond the object's extent across the fingers (5 mm a side)
GRIP_DEPTH_M = 0.03  # the grasp origin this far below the object's highest seen point ...
LOW_CLEARANCE_M = 0.015  # ... and at least this far above its lowest (the pads reach 1 cm below)


def mask_points(depth: np.ndarray, K: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(N, 3) camera-frame points, metres, of the mask's pixels with a depth return."""
    v, u = np.nonzero(mask & (depth > 0))
    z = depth[v, u].astype(np.float64)
    x = (u + 0.5 - K[0, 2]) / K[0, 0] * z  # pixel (u, v) covers [u, u + 1): its centre
    y = (v + 0.5 - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], axis=1)


def top_down_grasp(points_world: np.ndarray) -> tuple[np.ndarray, float]:
    """(T_world_grasp (4, 4), width in metres) of a grasp from straight above (N, 3) world points
    (z up): at their centroid, closing along their narrow principal axis on the table (x y),
    moved along it to the middle of their extent, opening to that extent plus ``MARGIN_M``."""
    xy = points_world[:, :2]
    centre = xy.mean(axis=0)
    _, axes = np.linalg.eigh(np.cov((xy - centre).T))  # eigenvalues ascending
    narrow = axes[:, 0]
    across = (xy - centre) @ narrow
    low_x, high_x = float(across.min()), float(across.max())
    centre = centre + 0.5 * (low_x + high_x) * narrow  # seen sides pull the centroid camera-wards
    top, low = points_world[:, 2].max(), points_world[:, 2].min()
    T = np.eye(4)
    T[:3, 0] = [narrow[0], narrow[1], 0.0]  # x: closing, horizontal
    T[:3, 2] = [0.0, 0.0, -1.0]  # z: approach, straight down
    T[:3, 1] = np.cross(T[:3, 2], T[:3, 0])  # y = z cross x
    T[:3, 3] = [centre[0], centre[1], max(top - GRIP_DEPTH_M, low + LOW_CLEARANCE_M)]
    return T, high_x - low_x + MARGIN_M


def own_method(
    depth: np.ndarray,
    K: np.ndarray,
    masks: list[np.ndarray],
    T_world_camera: np.ndarray,
    rng: np.random.Generator,
) -> list[dict]:
    """One top-down grasp a mask (:func:`top_down_grasp`), in the camera frame, in the masks'
    order; none for a mask with fewer than 3 points of depth."""
    T_camera_world = np.linalg.inv(T_world_camera)
    grasps = []
    for mask in masks:
        points = mask_points(depth, K, mask)
        if len(points) < 3:
            continue
        points_world = points @ T_world_camera[:3, :3].T + T_world_camera[:3, 3]
        T_world_grasp, width = top_down_grasp(points_world)
        grasps.append({"T_cam_grasp": T_camera_world @ T_world_grasp, "width": width})
    return grasps
