import numpy as np

from render.camera import (
    HSR_HEAD,
    CropWindow,
    backproject,
    crop_window,
    pixel_rays,
    project,
    resample_nearest,
)


def test_crop_intrinsics_see_the_same_rays_as_the_full_image():
    K = HSR_HEAD.K
    window = crop_window(np.array([0.07, -0.03, 1.3]), K, 0.3, 128)
    K_crop = window.K_crop(K)
    i, j = np.meshgrid(np.arange(128), np.arange(128), indexing="ij")
    crop_rays = pixel_rays(K_crop, 128, 128)
    u = window.x0 + (j + 0.5) * window.w / 128  # continuous full-image coordinates
    v = window.y0 + (i + 0.5) * window.h / 128
    full_rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    np.testing.assert_allclose(crop_rays, full_rays, atol=1e-12)


def test_crop_is_square_in_metres_and_centred_on_the_point():
    K = HSR_HEAD.K
    center = np.array([0.1, 0.05, 1.5])
    window = crop_window(center, K, 0.3, 128)
    K_crop = window.K_crop(K)
    assert np.isclose(K_crop[0, 0], K_crop[1, 1])
    assert np.isclose(K_crop[0, 0], 128 * 1.5 / 0.3)
    np.testing.assert_allclose(project(center, K_crop), [64.0, 64.0], atol=1e-9)
    # The crop's edges are 0.15 m either side of the centre at its depth.
    edge = np.linalg.solve(K_crop, [0.0, 64.0, 1.0]) * 1.5
    assert np.isclose(center[0] - edge[0], 0.15)


def test_backproject_then_project_returns_the_pixel_centres():
    K = HSR_HEAD.K
    depth = np.full((480, 640), 1.25)
    uv = project(backproject(depth, K), K)
    np.testing.assert_allclose(uv[7, 11], [11.5, 7.5], atol=1e-9)


def test_resample_nearest_reads_the_pixel_containing_each_crop_ray():
    image = np.arange(480 * 640, dtype=np.float64).reshape(480, 640)
    window = crop_window(np.array([0.0, 0.0, 1.0]), HSR_HEAD.K, 0.3, 64)
    crop = resample_nearest(image, window)
    rows, cols = window.source_pixels()
    assert crop[5, 9] == image[rows[5], cols[9]]
    # Crop pixel centres map inside the full-image pixel they read.
    u = window.x0 + (9 + 0.5) * window.w / 64
    assert cols[9] <= u < cols[9] + 1


def test_resample_outside_the_image_is_zero():
    image = np.ones((480, 640), dtype=np.float32)
    window = crop_window(np.array([0.55, 0.0, 1.0]), HSR_HEAD.K, 0.3, 32)  # right edge
    crop = resample_nearest(image, window)
    assert crop[:, -1].max() == 0 and crop[:, 0].min() == 1


def test_window_offset_is_the_largest_box_difference():
    rng = np.random.default_rng(3)
    for _ in range(200):
        a, b = (CropWindow(*rng.uniform(-50, 600, 4), 64) for _ in range(2))
        assert a.offset_from(b) == np.abs(a.box - b.box).max() == b.offset_from(a)
