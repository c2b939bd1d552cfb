"""Object poses and scales for synthetic views (the paper's Table 1).

A view is parameterised in the camera frame, starting from a *canonical view*: the object
upright (its z axis pointing up in the image, i.e. along camera -y), its -y axis facing the
camera, seen level. Three angles then turn it:

- ``azimuth`` about the object's own z axis (0 for cylindrical objects: the paper applies no
  variation about the rotational axis, so identical images never get different labels);
- ``elevation`` about the camera's x axis, tilting the object's top towards the camera (the
  camera looking down on it);
- ``roll`` about the camera's optical axis (in-plane rotation).

Each is drawn from ``view_angles_deg`` ("view angles limited between 0 and 45 degrees on each
axis"). The object centre sits at a distance ``U(distance_m)`` from the camera on the ray through
a uniformly drawn pixel of the central part of the image. Every pose gets ``scales_per_pose``
per-axis scales ``U(scale_range)^3``; for cylindrical objects x and y share one factor, so the
cross-section stays round and the symmetry (and so the labelling) stays true.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from render.camera import Intrinsics

# Canonical view: columns are the object's x, y, z axes in the camera frame.
R_CAM_CANONICAL = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


@dataclass(frozen=True)
class ViewParams:
    """What a pose was drawn from; recorded with every sample (radians, metres, pixels)."""

    azimuth: float
    elevation: float
    roll: float
    distance: float
    pixel: tuple[float, float]


@dataclass(frozen=True)
class PoseSampler:
    """Draws ``T_cam_obj`` and scales per Table 1. All ranges are closed intervals."""

    camera: Intrinsics
    view_angles_deg: tuple[float, float] = (0.0, 45.0)
    distance_m: tuple[float, float] = (1.0, 1.7)
    scale_range: tuple[float, float] = (0.8, 1.5)
    scales_per_pose: int = 5
    image_margin: float = 0.25  # fraction of width/height kept free at each image border

    def view(self, rng: np.random.Generator, cylindrical: bool) -> ViewParams:
        lo, hi = np.deg2rad(self.view_angles_deg)
        azimuth = 0.0 if cylindrical else rng.uniform(lo, hi)
        elevation, roll = rng.uniform(lo, hi, size=2)
        distance = rng.uniform(*self.distance_m)
        m = self.image_margin
        u = rng.uniform(m * self.camera.width, (1 - m) * self.camera.width)
        v = rng.uniform(m * self.camera.height, (1 - m) * self.camera.height)
        return ViewParams(
            float(azimuth), float(elevation), float(roll), float(distance), (float(u), float(v))
        )

    def scales(self, rng: np.random.Generator, cylindrical: bool) -> np.ndarray:
        """(scales_per_pose, 3) per-axis scale factors."""
        s = rng.uniform(*self.scale_range, size=(self.scales_per_pose, 3))
        if cylindrical:
            s[:, 1] = s[:, 0]
        return s


def pose_from_view(view: ViewParams, K: np.ndarray) -> np.ndarray:
    """(4, 4) ``T_cam_obj`` of a view (see module docstring)."""
    R = (
        Rotation.from_euler("z", view.roll).as_matrix()
        @ Rotation.from_euler("x", view.elevation).as_matrix()
        @ R_CAM_CANONICAL
        @ Rotation.from_euler("z", view.azimuth).as_matrix()
    )
    ray = np.linalg.solve(K, np.array([view.pixel[0], view.pixel[1], 1.0]))
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = view.distance * ray / np.linalg.norm(ray)
    return T
