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

import math
from dataclasses import dataclass

import numpy as np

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


def axis_rotation(axis: int, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` (radians) about coordinate axis ``axis`` (0 = x, 2 = z).

    Built from the half-angle quaternion, as scipy's ``Rotation.from_euler(...).as_matrix()``
    builds it, so its entries are the same floats (datasets made with scipy keep their bytes),
    at a fiftieth of the cost of constructing a ``Rotation``.
    """
    s, c = math.sin(angle / 2), math.cos(angle / 2)
    diag, off = c * c - s * s, 2 * s * c
    i, j = (axis + 1) % 3, (axis + 2) % 3
    R = np.zeros((3, 3))
    R[axis, axis] = s * s + c * c
    R[i, i] = R[j, j] = diag
    R[j, i], R[i, j] = off, -off
    return R


def pose_from_view(view: ViewParams, K: np.ndarray) -> np.ndarray:
    """(4, 4) ``T_cam_obj`` of a view (see module docstring); ``K`` (3, 3) zero-skew intrinsics."""
    R = (
        axis_rotation(2, view.roll)
        @ axis_rotation(0, view.elevation)
        @ R_CAM_CANONICAL
        @ axis_rotation(2, view.azimuth)
    )
    u, v = view.pixel
    ray = np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = view.distance * ray / np.linalg.norm(ray)
    return T
