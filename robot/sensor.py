"""The head camera's structured-light depth sensor (Kinect v1 / ASUS Xtion class), applied to an
ideal rendered depth image (docs/design.md section 6, "The head camera's sensor model").

:func:`structured_light_depth` turns an ideal (H, W) depth (metres along the optical axis, 0 = no
return) into what such a sensor returns, in this order:

1. Missing returns, decided on the ideal geometry: the projector's shadow (the projector sits
   ``baseline_m`` along the camera's +x axis, so background beside the left edge of anything in
   front is unlit: a band ``b f (1/z_near - 1/z_far)`` pixels wide), grazing incidence (dropped
   with a probability rising linearly from ``grazing_start_deg`` to 1 at ``grazing_end_deg``;
   the angle between the surface normal and the pixel's ray, from one-sided depth slopes so that
   a pixel beside a silhouette keeps its own surface's angle) and a small random dropout.
2. Lateral jitter: the image, its missing returns included, is resampled (nearest pixel, so
   foreground and background are never mixed into flying pixels) at a smooth random shift field,
   Gaussian with ``jitter_px`` per axis and low-passed by a Gaussian of ``jitter_smoothing_px``
   (ICL-NUIM's shifts, Handa et al. 2014, made spatially correlated as the block matcher's window
   correlates them). A pixel without an ideal return stays 0.
3. Axial noise: Gaussian in depth, so that together with step 4 the standard deviation is Nguyen,
   Izadi & Lovell's (2012) ``0.0012 + 0.0019 (z - 0.4)^2 + 0.0001 / sqrt(z) theta^2 /
   (pi/2 - theta)^2`` metres (growing with z^2): their sigma was measured on a quantised sensor,
   so the variance of the quantisation (``q^2 / 12``, ``q = z^2 step / (b f)``) is taken out of it.
4. Disparity quantisation: ``d = b f / z`` (``f = K[0, 0]``, pixels) rounded to ``step`` (1/8 px,
   Khoshelham & Elberink 2012), depth ``b f / d``; then depth outside ``range_m`` reads 0.

Frames and units: OpenCV camera frame, metres, pixels (pixel centres at +0.5), radians inside.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy.ndimage import gaussian_filter, gaussian_filter1d

from render.camera import pixel_rays


@dataclass(frozen=True)
class StructuredLightConfig:
    """Constants of a Kinect v1 / Xtion-class sensor; a feature is off at the noted value."""

    # Projector-camera baseline, m; the projector at +x of the depth camera (Khoshelham &
    # Elberink 2012, Sensors 12:1437: b ~ 7.5 cm).
    baseline_m: float = 0.075
    # Disparity quantisation step, px (Khoshelham & Elberink 2012: 1/8 px); 0 = none.
    disparity_step_px: float = 0.125
    # Axial noise of Nguyen, Izadi & Lovell 2012 (3DIMPVT), eq. sigma_z(z, theta), metres:
    # constant (m), quadratic coefficient (m / m^2) about z0 (m), angle coefficient (m^1.5).
    axial_constant_m: float = 0.0012
    axial_quadratic: float = 0.0019
    axial_z0_m: float = 0.4
    axial_angle: float = 0.0001
    # The angle term's hyperbola diverges at 90 deg; it is held at its value here, deg (Nguyen et
    # al. fit angles up to about 70-80 deg).
    axial_angle_max_deg: float = 80.0
    axial_noise: bool = True  # False = no axial noise
    # Lateral jitter: std of the pixel-shift field per axis, px (ICL-NUIM, Handa et al. 2014 /
    # Barron & Malik 2013: 0.5 px); 0 = none.
    jitter_px: float = 0.5
    # Gaussian low-pass of the shift field, px: shifts decorrelate over about the block
    # matcher's 9 x 9 correlation window (Konolige & Mihelich 2011, ROS kinect_calibration).
    jitter_smoothing_px: float = 2.0
    shadows: bool = True  # projector shadows (geometry, no constant of their own)
    # Grazing incidence: drop probability 0 at start, rising linearly to 1 at end, deg (returns
    # fade beyond 70-80 deg: Nguyen et al. 2012; Mallick, Das & Majumdar 2014, IEEE Sensors J.).
    grazing_start_deg: float = 70.0
    grazing_end_deg: float = 90.0
    grazing: bool = True  # False = no grazing dropout
    # Random dropout (speckle matching failures), fraction of pixels: a judgement, not measured.
    dropout: float = 0.005
    # Working range, m: depth outside reads 0 (Khoshelham & Elberink 2012 measure 0.5-5 m).
    range_m: tuple[float, float] = (0.5, 5.0)

    def __post_init__(self) -> None:
        checks = {
            "baseline_m must be > 0": self.baseline_m > 0,
            "disparity_step_px must be >= 0 (0 = no quantisation)": self.disparity_step_px >= 0,
            "jitter_px and jitter_smoothing_px must be >= 0": min(
                self.jitter_px, self.jitter_smoothing_px
            )
            >= 0,
            "dropout must be in [0, 1)": 0 <= self.dropout < 1,
            "need 0 <= grazing_start_deg < grazing_end_deg <= 90": 0
            <= self.grazing_start_deg
            < self.grazing_end_deg
            <= 90,
            "need 0 < range_m[0] < range_m[1]": 0 < self.range_m[0] < self.range_m[1],
        }
        for message, ok in checks.items():
            if not ok:
                raise ValueError(f"StructuredLightConfig: {message}")


def axial_sigma(z: np.ndarray, theta: np.ndarray, config: StructuredLightConfig) -> np.ndarray:
    """Nguyen et al.'s axial standard deviation (metres) at depth ``z`` (m) and incidence
    ``theta`` (rad, held at ``axial_angle_max_deg``), arrays of one shape."""
    z = np.asarray(z, dtype=np.float64)
    t = np.minimum(theta, math.radians(config.axial_angle_max_deg))
    angle = config.axial_angle / np.sqrt(np.maximum(z, 1e-6)) * t**2 / (math.pi / 2 - t) ** 2
    return config.axial_constant_m + config.axial_quadratic * (z - config.axial_z0_m) ** 2 + angle


def quantisation_step(z: np.ndarray, focal_px: float, config: StructuredLightConfig) -> np.ndarray:
    """Depth step (metres) between neighbouring disparity levels at depth ``z``:
    ``z^2 step / (b f)``."""
    return (
        np.asarray(z, dtype=np.float64) ** 2
        * config.disparity_step_px
        / (config.baseline_m * focal_px)
    )


def one_sided_slope(depth: np.ndarray, axis: int) -> np.ndarray:
    """(H, W) float64 depth change a pixel (m / px) along ``axis``: of the two one-sided
    differences to neighbours with a return, the smaller in magnitude (0 where neither has one),
    so that a pixel beside a depth edge takes its own surface's slope, not the jump's."""
    z = np.asarray(depth, dtype=np.float64)
    pad = [(1, 1) if a == axis else (0, 0) for a in range(2)]
    padded = np.pad(z, pad)
    n = z.shape[axis]
    before = np.take(padded, np.arange(0, n), axis=axis)
    after = np.take(padded, np.arange(2, n + 2), axis=axis)
    forward = np.where(after > 0, after - z, np.inf)
    backward = np.where(before > 0, z - before, np.inf)
    slope = np.where(np.abs(forward) <= np.abs(backward), forward, backward)
    return np.where(np.isfinite(slope), slope, 0.0)


def incidence_angle(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W) float64 angle (rad) between each pixel's surface normal and its viewing ray; 0 where
    depth is 0. With ``P(u, v) = z ray(u, v)``: ``n = dP/du x dP/dv``, ``dP/du = z_u ray +
    z (1/fx, 0, 0)``, ``dP/dv = z_v ray + z (0, 1/fy, 0)``, slopes from :func:`one_sided_slope`
    (edge-aware: the pixels beside a silhouette keep their surface's angle)."""
    z = np.asarray(depth, dtype=np.float64)
    rays = pixel_rays(K, *z.shape)
    du = one_sided_slope(z, 1)[..., None] * rays
    dv = one_sided_slope(z, 0)[..., None] * rays
    du[..., 0] += z / K[0, 0]
    dv[..., 1] += z / K[1, 1]
    n = np.cross(du, dv)
    norm = np.linalg.norm(n, axis=-1) * np.linalg.norm(rays, axis=-1)
    cos = np.abs(np.sum(n * rays, axis=-1)) / np.where(norm > 0, norm, 1.0)
    return np.where(z > 0, np.arccos(np.clip(cos, 0.0, 1.0)), 0.0)


def projector_shadow(depth: np.ndarray, baseline_focal: float) -> np.ndarray:
    """(H, W) bool pixels with a return that the projector, ``b`` along +x (``baseline_focal``
    = ``b f``, m px), cannot light: in the rectified pair the projector sees pixel ``u`` at
    ``u - b f / z``; a pixel is shadowed when a pixel to its right (towards the projector) maps
    to the same or a smaller projector column. What is seen is taken to extend back along its
    camera rays (a depth image cannot tell otherwise)."""
    valid = depth > 0
    u = np.arange(depth.shape[1]) + 0.5
    u_projector = np.where(valid, u - baseline_focal / np.where(valid, depth, 1.0), np.inf)
    right_min = np.minimum.accumulate(u_projector[:, ::-1], axis=1)[:, ::-1]
    right_min = np.concatenate([right_min[:, 1:], np.full((depth.shape[0], 1), np.inf)], axis=1)
    return valid & (u_projector >= right_min)


@functools.cache
def _gaussian_energy(sigma_px: float) -> float:
    """Sum of squares of ``gaussian_filter1d``'s kernel: the variance it leaves of white noise."""
    radius = int(4.0 * sigma_px + 0.5)
    impulse = np.zeros(4 * radius + 3)
    impulse[2 * radius + 1] = 1.0
    return float(np.sum(gaussian_filter1d(impulse, sigma_px, mode="constant") ** 2))


def shift_field(
    shape: tuple[int, int], rng: np.random.Generator, sigma_px: float, smoothing_px: float
) -> np.ndarray:
    """(2, H, W) float32 pixel shifts (rows, columns): stationary Gaussian, std ``sigma_px`` per
    axis, white noise low-passed by a Gaussian of ``smoothing_px`` (periodic boundary)."""
    white = rng.standard_normal((2, *shape), dtype=np.float32)
    if smoothing_px == 0:
        return sigma_px * white
    smooth = gaussian_filter(white, sigma=(0, smoothing_px, smoothing_px), mode="wrap")
    return smooth * np.float32(sigma_px / _gaussian_energy(smoothing_px))


def _checked(depth: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    depth, K = np.asarray(depth), np.asarray(K, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W) metres, got shape {depth.shape}")
    if K.shape != (3, 3) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"K must be (3, 3) pinhole intrinsics with fx, fy > 0, got {K.tolist()}")
    if not np.all(np.isfinite(depth)) or np.any(depth < 0):
        raise ValueError("depth must be finite and >= 0 (0 = no return): set NaN/inf pixels to 0")
    return depth.astype(np.float64), K


def structured_light_depth(
    depth: np.ndarray,
    K: np.ndarray,
    rng: np.random.Generator,
    config: StructuredLightConfig = StructuredLightConfig(),
) -> np.ndarray:
    """What the sensor returns for the ideal (H, W) ``depth`` (metres, 0 = no return) seen
    through intrinsics ``K`` (3, 3, pixels): (H, W) float32 metres, 0 = no return; see the module
    docstring. All randomness comes from ``rng``."""
    z, K = _checked(depth, K)
    baseline_focal = config.baseline_m * K[0, 0]
    valid = z > 0
    theta = incidence_angle(z, K)
    drop = np.full(z.shape, config.dropout)
    if config.grazing:
        start, end = math.radians(config.grazing_start_deg), math.radians(config.grazing_end_deg)
        grazing = np.clip((theta - start) / (end - start), 0.0, 1.0)
        drop = 1.0 - (1.0 - grazing) * (1.0 - drop)
    returned = valid & (rng.random(z.shape) >= drop)
    if config.shadows:
        returned &= ~projector_shadow(z, baseline_focal)
    if config.jitter_px > 0:
        shift = shift_field(z.shape, rng, config.jitter_px, config.jitter_smoothing_px)
        h, w = z.shape
        rows = np.clip(np.rint(np.arange(h)[:, None] + shift[0]), 0, h - 1).astype(np.intp)
        cols = np.clip(np.rint(np.arange(w)[None, :] + shift[1]), 0, w - 1).astype(np.intp)
        z, theta, returned = z[rows, cols], theta[rows, cols], returned[rows, cols] & valid
    z = np.where(returned, z, 0.0)
    if config.axial_noise:
        total = axial_sigma(z, theta, config)
        step = quantisation_step(z, K[0, 0], config)
        added = np.sqrt(np.maximum(total**2 - step**2 / 12.0, 0.0))
        z = np.where(returned, z + added * rng.standard_normal(z.shape), 0.0)
    if config.disparity_step_px > 0:
        step = config.disparity_step_px
        levels = np.rint(baseline_focal / np.where(z > 0, z, np.inf) / step)
        z = np.where(levels > 0, baseline_focal / (np.maximum(levels, 1.0) * step), 0.0)
    near, far = config.range_m
    return np.where(returned & (z >= near) & (z <= far), z, 0.0).astype(np.float32)
