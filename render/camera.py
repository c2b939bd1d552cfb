"""Pinhole cameras and crop windows (OpenCV convention: x right, y down, z forward).

Pixel (u, v) covers [u, u+1) x [v, v+1); its centre is at (u + 0.5, v + 0.5). An intrinsic matrix
``K`` maps a camera-frame point ``p`` to continuous image coordinates ``K @ p / p[2]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """A pinhole camera: focal lengths and principal point in pixels, image size in pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 intrinsic matrix."""
        return intrinsic_matrix(self.fx, self.fy, self.cx, self.cy)

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int) -> Intrinsics:
        K = np.asarray(K, dtype=np.float64)
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), width, height)

    def as_dict(self) -> dict[str, float | int]:
        return {
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "width": self.width,
            "height": self.height,
        }


# Toyota HSR head RGB-D camera (Xtion), docs/design.md section 6.
HSR_HEAD = Intrinsics(fx=538.391, fy=538.085, cx=315.307, cy=233.048, width=640, height=480)


def intrinsic_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """(3, 3) float64 pinhole matrix."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def pixel_rays(K: np.ndarray, height: int, width: int) -> np.ndarray:
    """(H, W, 3) float64 rays ``inv(K) @ [u + 0.5, v + 0.5, 1]`` through every pixel centre (z = 1).

    Multiplying by a depth image (metres along z) gives the camera-frame point of every pixel.
    """
    u = np.arange(width) + 0.5
    v = np.arange(height) + 0.5
    rays = np.empty((height, width, 3))
    rays[..., 0] = ((u - K[0, 2]) / K[0, 0])[None, :]
    rays[..., 1] = ((v - K[1, 2]) / K[1, 1])[:, None]
    rays[..., 2] = 1.0
    return rays


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W, 3) float64 camera-frame points of a depth image (metres, 0 = no return -> 0 point)."""
    return pixel_rays(K, *depth.shape) * depth[..., None]


def project(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(..., 2) continuous image coordinates of camera-frame points (..., 3) with z > 0."""
    uvw = points @ K.T
    return uvw[..., :2] / uvw[..., 2:3]


@dataclass(frozen=True)
class CropWindow:
    """A window of a full image, resampled to ``size`` x ``size`` pixels.

    ``x0, y0, w, h`` are in continuous full-image pixel coordinates (the window's top-left corner
    and extent). Crop pixel (i, j) sees what the full-image ray through
    ``(x0 + (j + 0.5) * w / size, y0 + (i + 0.5) * h / size)`` sees.
    """

    x0: float
    y0: float
    w: float
    h: float
    size: int

    @property
    def box(self) -> np.ndarray:
        """(4,) float64 ``(x0, y0, w, h)`` in full-image pixels."""
        return np.array([self.x0, self.y0, self.w, self.h])

    def offset_from(self, other: CropWindow) -> float:
        """Largest difference of the two windows' ``x0, y0, w, h``, in full-image pixels."""
        return max(
            abs(self.x0 - other.x0),
            abs(self.y0 - other.y0),
            abs(self.w - other.w),
            abs(self.h - other.h),
        )

    def K_crop(self, K: np.ndarray) -> np.ndarray:
        """(3, 3) intrinsics of the ``size`` x ``size`` crop, given the full image's ``K``."""
        sx, sy = self.size / self.w, self.size / self.h
        return intrinsic_matrix(
            K[0, 0] * sx, K[1, 1] * sy, (K[0, 2] - self.x0) * sx, (K[1, 2] - self.y0) * sy
        )

    def source_pixels(self) -> tuple[np.ndarray, np.ndarray]:
        """Integer full-image pixel indices (rows (S,), cols (S,)) sampled by nearest resampling."""
        j = np.arange(self.size) + 0.5
        cols = np.floor(self.x0 + j * self.w / self.size).astype(np.int64)
        rows = np.floor(self.y0 + j * self.h / self.size).astype(np.int64)
        return rows, cols


def crop_window(center_cam: np.ndarray, K: np.ndarray, extent_m: float, size: int) -> CropWindow:
    """The paper's crop: centred on the projection of ``center_cam`` and ``extent_m`` wide there.

    Args:
        center_cam: (3,) camera-frame point in metres (the mask's 3D centroid), z > 0.
        K: (3, 3) full-image intrinsics.
        extent_m: side of the window in metres at the centroid's depth (0.3 in the paper).
        size: output side in pixels (128 in the paper).

    The window is square in metres, so the crop's focal lengths are equal:
    ``size * z / extent_m``.
    """
    z = float(center_cam[2])
    if not np.isfinite(z) or z <= 0:
        raise ValueError(f"crop centre must lie in front of the camera, got z = {z}")
    u, v = project(np.asarray(center_cam, dtype=np.float64), K)
    w = extent_m * K[0, 0] / z
    h = extent_m * K[1, 1] / z
    return CropWindow(float(u - w / 2), float(v - h / 2), float(w), float(h), int(size))


def resample_nearest(image: np.ndarray, window: CropWindow) -> np.ndarray:
    """Nearest-neighbour resampling of a full image (H, W, ...) into the window (S, S, ...).

    Pixels outside the image read 0 (no return / background).
    """
    rows, cols = window.source_pixels()
    valid_r = (rows >= 0) & (rows < image.shape[0])
    valid_c = (cols >= 0) & (cols < image.shape[1])
    out = image[
        np.clip(rows, 0, image.shape[0] - 1)[:, None], np.clip(cols, 0, image.shape[1] - 1)[None, :]
    ]
    inside = valid_r[:, None] & valid_c[None, :]
    return np.where(inside.reshape(inside.shape + (1,) * (out.ndim - 2)), out, 0).astype(
        image.dtype
    )
