"""The structured-light sensor model (robot/sensor.py) on analytic depth images: planes and a box
in front of a plane, each mechanism switched on alone and checked against geometry or statistics
derived here, not through the model's own helpers."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from robot.sensor import (
    StructuredLightConfig,
    incidence_angle,
    shift_field,
    structured_light_depth,
)

F = 538.391  # the head camera's fx (robot/hsr.py), px
B = 0.075  # Kinect v1 / Xtion baseline, m
NONE = StructuredLightConfig(
    disparity_step_px=0.0,
    axial_noise=False,
    jitter_px=0.0,
    shadows=False,
    grazing=False,
    dropout=0.0,
)  # every mechanism off: tests switch on the one they check


def intrinsics(height: int, width: int) -> np.ndarray:
    """(3, 3) the head camera's focal length, principal point at the image centre."""
    return np.array([[F, 0, width / 2], [0, F, height / 2], [0, 0, 1.0]])


def rays(height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) x and y of every pixel centre's ray (x, y, 1) for ``intrinsics``."""
    v, u = np.mgrid[0:height, 0:width] + 0.5
    return (u - width / 2) / F, (v - height / 2) / F


def tilted_plane(height: int, width: int, tilt_deg: float, z0: float = 1.0):
    """(depth, theta): a plane through (0, 0, z0) whose normal is tilted by ``tilt_deg`` from the
    optical axis about the image x axis (far side up), analytic depth (m) and the angle (rad)
    between its normal and every pixel's ray."""
    a = math.radians(tilt_deg)
    n = np.array([0.0, -math.sin(a), -math.cos(a)])  # unit normal facing the camera
    x, y = rays(height, width)
    along = -(n[1] * y + n[2])  # -n . ray
    depth = z0 * math.cos(a) / along
    theta = np.arccos(along / np.sqrt(x**2 + y**2 + 1.0))
    return depth.astype(np.float32), theta


def nguyen_sigma(z: float | np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Nguyen, Izadi & Lovell 2012: axial std (m) at depth z (m), incidence theta (rad)."""
    return (
        0.0012 + 0.0019 * (z - 0.4) ** 2 + 0.0001 / np.sqrt(z) * theta**2 / (np.pi / 2 - theta) ** 2
    )


def test_disparity_is_quantised_to_an_eighth_of_a_pixel():
    """Every depth is b f / (k / 8) for the integer k nearest 8 b f / z, and on a ramp through
    many levels neighbouring levels z_k > z_(k+1) differ by z^2 / (8 b f), exactly so with z^2 =
    z_k z_(k+1) (8 b f / k - 8 b f / (k + 1) = 8 b f / (k (k + 1))). float32 output: relative
    error 6e-8, so k (< 600) is an integer within 1e-4 and a step (>= 0.5 mm) within 1e-4."""
    config = replace(NONE, disparity_step_px=0.125)
    for z in (0.6, 1.0, 1.5, 3.0):
        ramp = np.linspace(z, z * 1.05, 2000, dtype=np.float32).reshape(20, 100)
        out = structured_light_depth(ramp, intrinsics(20, 100), np.random.default_rng(0), config)
        k = 8 * B * F / out.astype(np.float64)
        np.testing.assert_allclose(k, np.rint(k), atol=1e-4)
        # The nearest level in disparity: |d - k / 8| <= 1 / 16, so |z - z_k| <= z z_k / (16 b f).
        error = np.abs(out.astype(np.float64) - ramp)
        assert np.all(error <= ramp * out.astype(np.float64) / (16 * B * F) + 1e-6)
        levels = np.unique(out.astype(np.float64))
        assert levels.size > 5  # the ramp crosses several levels, none skipped:
        np.testing.assert_allclose(
            np.diff(levels), levels[:-1] * levels[1:] / (8 * B * F), rtol=1e-3
        )


@pytest.mark.parametrize("z", [0.6, 1.0, 1.5])
def test_axial_noise_matches_nguyen_on_planes(z):
    """Residuals over N pixels of a fronto-parallel plane, divided by Nguyen's sigma at each
    pixel's incidence angle, have mean square 1 with standard error sqrt(2 / N) (chi-square);
    5 standard errors bound it. Quantisation off: no part of the variance is taken out."""
    h, w = 96, 128
    depth = np.full((h, w), z, dtype=np.float32)
    x, y = rays(h, w)
    theta = np.arccos(1.0 / np.sqrt(x**2 + y**2 + 1.0))  # the plane's normal is the optical axis
    config = replace(NONE, axial_noise=True)
    out = structured_light_depth(depth, intrinsics(h, w), np.random.default_rng(1), config)
    ratio = (out.astype(np.float64) - z) / nguyen_sigma(z, theta)
    # float32 output: rounding error z * 6e-8 << sigma (1.2 mm).
    assert np.mean(ratio**2) == pytest.approx(1.0, abs=5 * math.sqrt(2 / ratio.size))
    assert abs(np.mean(ratio)) < 5 / math.sqrt(ratio.size)


def test_noise_and_quantisation_together_keep_nguyen_total_variance():
    """With quantisation on, the variance added is Nguyen's minus q^2 / 12, so the output's
    variance is Nguyen's (Sheppard's correction; exact to exp(-2 pi^2 sigma^2 / q^2) < 1e-3 at
    1 m, sigma / q = 0.64); the spread of sample variances over N pixels is 2 / N relative, plus
    the one plane's offset against the level grid, which Sheppard's correction averages over,
    so planes at 40 depths across one level are pooled."""
    h, w = 48, 64
    q = 1.0 / (8 * B * F)  # level spacing at 1 m
    x, y = rays(h, w)
    theta = np.arccos(1.0 / np.sqrt(x**2 + y**2 + 1.0))
    rng = np.random.default_rng(2)
    config = replace(NONE, axial_noise=True, disparity_step_px=0.125)
    squares = []
    for z in 1.0 + q * np.linspace(0, 1, 40, endpoint=False):
        depth = np.full((h, w), z, dtype=np.float32)
        out = structured_light_depth(depth, intrinsics(h, w), rng, config)
        squares.append(((out.astype(np.float64) - z) / nguyen_sigma(z, theta)) ** 2)
    n = np.size(squares)
    assert np.mean(squares) == pytest.approx(1.0, abs=5 * math.sqrt(2 / n) + 0.01)


def test_shift_field_is_smooth_gaussian_with_the_low_pass_correlation():
    """Low-passed white noise: std ``sigma`` per axis, and correlation at lag 1 equal to the
    kernel's autocorrelation sum g_i g_(i+1) / sum g_i^2 (about exp(-1 / (4 s^2)) = 0.94 at
    s = 2 px), unlike independent shifts (0). The estimates over 480 x 640 pixels with about
    4 pi s^2 ~ 50 pixels per independent patch err by ~ 1 / sqrt(6000) ~ 0.013; 0.05 bounds it."""
    s, sigma = 2.0, 0.5
    field = shift_field((480, 640), np.random.default_rng(3), sigma, s)
    i = np.arange(-8, 9)
    g = np.exp(-(i**2) / (2 * s**2))
    expected = np.sum(g[:-1] * g[1:]) / np.sum(g**2)
    for axis_field in field:
        assert np.std(axis_field) == pytest.approx(sigma, rel=0.05)
        for lagged, base in (
            (axis_field[:, 1:], axis_field[:, :-1]),
            (axis_field[1:], axis_field[:-1]),
        ):
            assert np.corrcoef(lagged.ravel(), base.ravel())[0, 1] == pytest.approx(
                expected, abs=0.05
            )
    independent = shift_field((480, 640), np.random.default_rng(3), sigma, 0.0)[0]
    assert abs(np.corrcoef(independent[:, 1:].ravel(), independent[:, :-1].ravel())[0, 1]) < 0.02


def test_lateral_jitter_moves_pixels_and_keeps_a_planes_mean():
    """On a plane tilted 50 deg the jitter moves depth (a pixel takes a neighbour's value: about
    a third of the pixels at 0.5 px per axis) and keeps the mean: shifts are zero-mean and depth
    is near-linear across a pixel, so the mean moves by at most the depth gradient times the
    mean shift, whose std over ~N / 50 independent patches is 0.5 / sqrt(N / 50) px."""
    h, w = 96, 128
    depth, _ = tilted_plane(h, w, 50.0)
    config = replace(NONE, jitter_px=0.5)
    out = structured_light_depth(depth, intrinsics(h, w), np.random.default_rng(4), config)
    assert np.all(out > 0)
    moved = np.mean(out != depth)
    assert 0.2 < moved < 0.6
    gradient = np.mean(np.abs(np.diff(depth.astype(np.float64), axis=0)))  # m per pixel
    bound = 5 * gradient * 0.5 / math.sqrt(depth.size / 50)
    assert abs(np.mean(out, dtype=np.float64) - np.mean(depth, dtype=np.float64)) < bound


def test_projector_shadow_is_a_band_left_of_a_box_of_the_disparity_difference():
    """A box face at z1 in front of a plane at z2: the projector, b along +x, cannot light the
    plane over b f (1/z1 - 1/z2) pixels left of the box's left edge; nothing on its right, on
    the box, or elsewhere is lost. Pixel centres make the band's width exact to +- 1 px."""
    h, w, z1, z2 = 32, 160, 0.8, 1.3
    depth = np.full((h, w), z2, dtype=np.float32)
    left, right = 70, 110
    depth[:, left:right] = z1
    config = replace(NONE, shadows=True)
    out = structured_light_depth(depth, intrinsics(h, w), np.random.default_rng(5), config)
    band = B * F * (1 / z1 - 1 / z2)
    lost = out == 0
    assert np.all(lost[:, left:] == False)  # noqa: E712 (elementwise)
    for row in lost[:, :left]:
        columns = np.flatnonzero(row)
        assert columns.size and columns.max() == left - 1  # touching the box
        assert np.all(np.diff(columns) == 1)  # one band
        assert abs(columns.size - band) <= 1


def test_grazing_planes_lose_most_returns_near_90_deg_and_none_at_20():
    """Each pixel is lost with probability p(theta) (linear from 70 to 90 deg, theta the
    analytic angle between the plane's normal and the ray) or the dropout: the lost fraction
    matches the mean of those probabilities within 5 binomial standard errors plus 0.03 for the
    normals estimated from the depth (0.6 deg of error moves p by 0.03)."""
    h, w = 48, 96
    config = replace(NONE, grazing=True, dropout=0.005)
    for tilt, most in ((85.0, True), (20.0, False)):
        depth, theta = tilted_plane(h, w, tilt)
        out = structured_light_depth(depth, intrinsics(h, w), np.random.default_rng(6), config)
        p = np.clip((np.degrees(theta) - 70.0) / 20.0, 0.0, 1.0)
        p = 1 - (1 - p) * (1 - config.dropout)
        lost = np.mean(out == 0)
        assert lost == pytest.approx(
            np.mean(p), abs=5 * math.sqrt(np.mean(p * (1 - p)) / p.size) + 0.03
        )
        assert (lost > 0.6) if most else (lost < 0.02)


def test_a_silhouette_keeps_its_surfaces_incidence_and_loses_no_grazing_returns():
    """A box face (z 0.8 m) in front of a plane (1.2 m), both facing the camera: every pixel's
    incidence is its fronto-parallel surface's, arccos(1 / |ray|), beside the 40 cm jump too
    (depths are constant on each surface, so the one-sided slopes are exactly 0), and grazing
    dropout, on alone, removes nothing (the steepest ray here is 6 deg off the axis)."""
    h, w = 48, 96
    depth = np.full((h, w), 1.2)
    depth[12:36, 30:70] = 0.8
    x, y = rays(h, w)
    expected = np.arccos(1.0 / np.sqrt(x**2 + y**2 + 1.0))
    np.testing.assert_allclose(incidence_angle(depth, intrinsics(h, w)), expected, atol=1e-9)
    config = replace(NONE, grazing=True)
    out = structured_light_depth(depth, intrinsics(h, w), np.random.default_rng(0), config)
    np.testing.assert_array_equal(out, depth.astype(np.float32))


def test_the_whole_model_is_deterministic_keeps_zeros_and_the_range():
    """Every mechanism on: the same rng state gives the same image, another a different one;
    pixels without an ideal return and depths outside the sensor's range read 0; float32 and
    shape preserved."""
    h, w = 60, 80
    depth, _ = tilted_plane(h, w, 40.0)
    depth[:, :10] = 0.0
    depth[:5] = 0.4  # nearer than the 0.5 m range
    K = intrinsics(h, w)
    config = StructuredLightConfig()
    out = structured_light_depth(depth, K, np.random.default_rng(7), config)
    assert out.dtype == np.float32 and out.shape == depth.shape
    np.testing.assert_array_equal(out, structured_light_depth(depth, K, np.random.default_rng(7)))
    assert not np.array_equal(out, structured_light_depth(depth, K, np.random.default_rng(8)))
    assert np.all(out[:, :10] == 0) and np.all(out[:4] == 0)
    kept = out[out > 0]
    assert kept.size > 0.8 * (h - 5) * (w - 10)
    assert kept.min() >= 0.5 and kept.max() <= 5.0


def test_bad_input_is_named():
    K = intrinsics(4, 4)
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        structured_light_depth(np.ones((4, 4, 1)), K, np.random.default_rng(0))
    with pytest.raises(ValueError, match="NaN"):
        structured_light_depth(np.full((4, 4), np.nan), K, np.random.default_rng(0))
    with pytest.raises(ValueError, match="K must be"):
        structured_light_depth(np.ones((4, 4)), np.eye(2), np.random.default_rng(0))
    with pytest.raises(ValueError, match="grazing"):
        StructuredLightConfig(grazing_start_deg=95.0)
