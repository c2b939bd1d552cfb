"""The fused data-generation kernels against the unfused paths they replace (second implementations).

Every comparison here is exact (bytes, or ``==`` on floats): each fused kernel does the same IEEE
operations in the same order as the path it replaces (numba compiles without fast-math, so
nothing is reassociated or contracted), so any difference is a bug, not rounding.
"""

from __future__ import annotations

import numpy as np
import pytest

from render import kernels, packing
from render.camera import CropWindow
from render.preprocess import NORMAL_SIGMA_PX, finish_crop, intrinsic_params, normal_radius_px
from render.shards import decode_images

RESOLUTION_M = 1e-4
SIZE = 48  # crop side: small keeps the test quick, every code path is still taken
K_FULL = np.array([[538.4, 0.0, 315.3], [0.0, 538.1, 233.0], [0.0, 0.0, 1.0]])


def random_crop(rng: np.random.Generator) -> tuple[CropWindow, np.ndarray]:
    """A window and its quantised (S, S) float32 depth: a tilted, curved surface 0.8-1.6 m away
    on random blobs (one may touch the border, one may be a single pixel wide), with holes."""
    window = CropWindow(*rng.uniform(150, 250, 2), *(2 * [rng.uniform(60, 120)]), SIZE)
    i, j = np.mgrid[0:SIZE, 0:SIZE]
    mask = np.zeros((SIZE, SIZE), dtype=bool)
    for _ in range(rng.integers(1, 4)):
        ci, cj, r = rng.uniform(-4, SIZE + 4, 2).tolist() + [rng.uniform(2, SIZE / 2)]
        mask |= (i - ci) ** 2 + (j - cj) ** 2 < r * r
    mask[rng.integers(SIZE), :] |= rng.random() < 0.5  # a one-pixel-high stripe
    mask &= rng.random((SIZE, SIZE)) > rng.uniform(0, 0.15)  # holes
    z0, (gi, gj), curve = rng.uniform(0.8, 1.6), rng.normal(0, 4e-3, 2), rng.uniform(-1e-4, 1e-4)
    surface = z0 + gi * i + gj * j + curve * ((i - SIZE / 2) ** 2 + (j - SIZE / 2) ** 2)
    depth = np.where(mask, surface, 0.0).astype(np.float32)
    kernels.quantise_and_measure(depth, RESOLUTION_M, *intrinsic_params(window.K_crop(K_FULL)))
    return window, depth


def random_surface_points(rng: np.random.Generator, depth: np.ndarray, K: np.ndarray, n: int):
    """(n, 3) points near the crop's surface (on it, in front, behind, outside the image) and
    random unit normals (n, 3), as posed surface samples are."""
    u, v = rng.uniform(-5, SIZE + 5, (2, n))
    inside = (u >= 0) & (u < SIZE) & (v >= 0) & (v < SIZE)
    z = np.full(n, 1.2)
    z[inside] = depth[v[inside].astype(int), u[inside].astype(int)]
    z = np.where(z > 0, z, 1.2) + rng.choice([0.0, 0.002, -0.002, 0.02, -0.02], n)
    points = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return points, normals


def unfused_record(window, depth, points, normals, tolerance):
    """The stored bytes, centre and extent as finish_crop, visible_points and a numpy encoder
    give them (the path :func:`render.packing.sample_record` replaced)."""
    crop = finish_crop(window, K_FULL, depth, depth > 0)
    params = intrinsic_params(crop.K_crop)
    visible = kernels.visible_points(points, normals, crop.depth, *params, tolerance)
    mask = crop.mask
    depth_q = np.clip(np.rint(crop.depth[mask].astype(np.float64) / RESOLUTION_M), 1, 65535)
    normals_q = np.rint(crop.normals[mask].astype(np.float64) * 127.0).astype(np.int8)
    blob = b"".join(
        [
            np.packbits(mask.ravel()).tobytes(),
            depth_q.astype("<u2").tobytes(),
            normals_q.tobytes(),
            np.packbits(visible).tobytes(),
        ]
    )
    return blob, crop, visible, depth_q, normals_q


@pytest.mark.parametrize("seed", range(12))
def test_sample_record_is_the_unfused_path_byte_for_byte(seed):
    rng = np.random.default_rng(seed)
    window, depth = random_crop(rng)
    K_crop = window.K_crop(K_FULL)
    points, normals = random_surface_points(rng, depth, K_crop, int(rng.integers(50, 400)))
    tolerance = 0.005
    want, crop, visible, depth_q, normals_q = unfused_record(
        window, depth, points, normals, tolerance
    )
    blob, center, extent, count, n_visible = packing.sample_record(
        depth,
        *intrinsic_params(K_crop),
        NORMAL_SIGMA_PX,
        normal_radius_px(NORMAL_SIGMA_PX),
        RESOLUTION_M,
        points,
        normals,
        tolerance,
    )
    assert blob.tobytes() == want
    assert count == crop.mask.sum() and n_visible == visible.sum() > 0
    assert center.tolist() == crop.vdnoc_center.tolist()
    assert extent.tolist() == crop.vdnoc_extent.tolist()
    # And the shard reader decodes it to the crop's own quantised images.
    images = decode_images(blob.tobytes(), SIZE, len(points))
    np.testing.assert_array_equal(images.depth_q[crop.mask], depth_q)
    np.testing.assert_array_equal(images.depth_q > 0, crop.mask)
    np.testing.assert_array_equal(images.normals_q[crop.mask], normals_q)
    np.testing.assert_array_equal(np.unpackbits(images.visible_bits, count=len(points)), visible)


def test_sample_record_of_an_empty_crop_is_its_mask_and_visibility_bits():
    points = np.array([[0.0, 0.0, 1.0]])
    blob, _, _, count, visible = packing.sample_record(
        np.zeros((8, 8), np.float32), 50.0, 50.0, 4.0, 4.0, 2.0, 4, 1e-4, points, -points, 0.01
    )
    assert count == visible == 0 and blob.tobytes() == bytes(8 + 1)


def numpy_quantise_and_measure(depth: np.ndarray, step: float, K: np.ndarray):
    """Quantise as generation stores depth, then the mean point of ``depth > 0`` (numpy)."""
    steps = np.maximum(np.rint(depth.astype(np.float64) / step), 1)
    q = np.where(depth > 0, steps * step, 0).astype(np.float32)
    rows, cols = np.nonzero(q > 0)
    z = q[rows, cols].astype(np.float64)
    points = np.stack(
        [(cols + 0.5 - K[0, 2]) / K[0, 0] * z, (rows + 0.5 - K[1, 2]) / K[1, 1] * z, z], axis=1
    )
    h, w = depth.shape
    border = bool(np.any((rows == 0) | (cols == 0) | (rows == h - 1) | (cols == w - 1)))
    return q, points, border


@pytest.mark.parametrize("seed", range(4))
def test_quantise_and_measure_in_one_sweep_is_quantise_then_mean(seed):
    rng = np.random.default_rng(100 + seed)
    window, _ = random_crop(rng)
    K = window.K_crop(K_FULL)
    depth = np.where(rng.random((SIZE, SIZE)) < 0.4, rng.uniform(0.5, 2.0, (SIZE, SIZE)), 0).astype(
        np.float32
    )
    want, points, border = numpy_quantise_and_measure(depth, RESOLUTION_M, K)
    mean, on_border, count = kernels.quantise_and_measure(depth, RESOLUTION_M, *intrinsic_params(K))
    assert depth.tobytes() == want.tobytes()
    assert count == len(points) and on_border == border
    # cumsum adds the points in row-major order, as the kernel does (mean() would sum pairwise).
    assert mean.tolist() == (points.cumsum(axis=0)[-1] / len(points)).tolist()


def numpy_metric_depth(raw: np.ndarray, c: float, d: float, far_cut: np.float32) -> np.ndarray:
    """render.mjdepth's former numpy conversion of a GL depth read-back."""
    z = (np.float64(d) / (raw.astype(np.float64) + np.float64(c))).astype(np.float32)
    z[raw <= 0.0] = 0.0
    z[z >= far_cut] = 0.0
    return np.flipud(z).copy()


def test_metric_depth_is_the_numpy_conversion():
    rng = np.random.default_rng(7)
    far, near = np.float32(10.0), np.float32(0.05)
    c = np.float32(-0.5) * (-(far + near) / (far - near)) - np.float32(0.5)
    d = np.float32(-0.5) * (-(np.float32(2) * far * near) / (far - near))
    raw = rng.uniform(-0.05, 1.0, (37, 53)).astype(np.float32)
    raw[rng.random(raw.shape) < 0.2] = 0.0
    raw.flat[:300] = (d / rng.uniform(9.99, 10.0, 300) - c).astype(np.float32)  # at the far cut
    far_cut = np.float32(far * 0.9999)
    want = numpy_metric_depth(raw, float(c), float(d), far_cut)
    assert (want == 0).any() and (want > 0).any()
    got = kernels.metric_depth(raw, float(c), float(d), far_cut)
    assert got.tobytes() == want.tobytes()


@pytest.mark.parametrize("seed", range(4))
def test_smoothed_depth_is_scipys_normalised_gaussian_convolution(seed):
    """Against ``scipy.ndimage`` in float64 (a second implementation; float32 sums: 1e-5)."""
    from scipy import ndimage

    _, depth = random_crop(np.random.default_rng(100 + seed))
    valid = depth > 0
    radius = normal_radius_px(NORMAL_SIGMA_PX)
    rows, cols = np.nonzero(valid)
    r0, r1 = max(rows.min() - 3, 0), min(rows.max() + 4, SIZE)
    c0, c1 = max(cols.min() - 3, 0), min(cols.max() + 4, SIZE)
    ours = kernels.smoothed_depth(depth, valid, NORMAL_SIGMA_PX, radius, r0, r1, c0, c1)

    def blur(image: np.ndarray) -> np.ndarray:
        truncate = radius / NORMAL_SIGMA_PX
        return ndimage.gaussian_filter(image, NORMAL_SIGMA_PX, mode="constant", truncate=truncate)

    num, den = blur(depth.astype(np.float64) * valid), blur(valid.astype(np.float64))
    expected = np.where(den > 1e-4, num / np.where(den > 1e-4, den, 1.0), 0.0)[r0:r1, c0:c1]
    np.testing.assert_allclose(ours, expected, rtol=1e-5, atol=1e-6)
