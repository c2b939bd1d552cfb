"""Normals, VD-NOC and the crop against analytic answers and direct numpy formulas."""

import numpy as np
import pytest

from render.camera import HSR_HEAD, crop_window, pixel_rays
from render.preprocess import (
    PreprocessError,
    finish_crop,
    from_vdnoc,
    preprocess,
    surface_normals,
    to_vdnoc,
    vdnoc_normalisation,
)

K = HSR_HEAD.K


def plane_depth(normal: np.ndarray, offset: float, K: np.ndarray, h: int, w: int) -> np.ndarray:
    """Depth of the plane n . p = offset seen through K (analytic)."""
    rays = pixel_rays(K, h, w)
    return (offset / (rays @ normal)).astype(np.float32)


def sphere_depth(center: np.ndarray, radius: float, K: np.ndarray, h: int, w: int):
    rays = pixel_rays(K, h, w)
    d = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    b = d @ center
    disc = b**2 - (center @ center - radius**2)
    t = b - np.sqrt(np.maximum(disc, 0))
    depth = np.where(disc > 0, t * d[..., 2], 0.0).astype(np.float32)
    return depth, d * t[..., None]


def test_normals_of_a_tilted_plane_are_its_normal_facing_the_camera():
    n = np.array([0.3, -0.4, -1.0])
    n /= np.linalg.norm(n)
    depth = plane_depth(n, -1.2 * abs(n[2]), K, 480, 640)
    mask = np.zeros(depth.shape, bool)
    mask[200:280, 300:400] = True
    normals = surface_normals(depth, mask, K)
    # Beyond the filter radius plus one from the edge, the window is whole: the exact normal.
    inner = np.zeros_like(mask)
    inner[206:274, 306:394] = True
    np.testing.assert_allclose(normals[inner], np.broadcast_to(n, (inner.sum(), 3)), atol=2e-3)
    # At the edge the window is one-sided (no blur into the background): close, not exact.
    angle = np.degrees(np.arccos(np.clip(normals[mask] @ n, -1, 1)))
    assert angle.max() < 15.0
    assert (normals[~mask] == 0).all()


def test_normals_of_a_sphere_point_radially_outwards():
    center = np.array([0.02, -0.01, 1.1])
    window = crop_window(center, K, 0.3, 128)
    K_crop = window.K_crop(K)
    depth, points = sphere_depth(center, 0.08, K_crop, 128, 128)
    mask = depth > 0
    normals = surface_normals(depth, mask, K_crop)
    expected = (points - center) / 0.08
    # Away from the silhouette (where smoothing and grazing angles bend the estimate).
    inner = (
        np.linalg.norm(
            points - center - ((points - center) @ [0, 0, 1])[..., None] * [0, 0, 1], axis=-1
        )
        < 0.05
    )
    inner &= mask
    angle = np.degrees(np.arccos(np.clip((normals[inner] * expected[inner]).sum(-1), -1, 1)))
    assert np.median(angle) < 1.0 and angle.max() < 5.0


def test_vdnoc_follows_equation_one():
    center = np.array([0.0, 0.0, 1.2])
    window = crop_window(center, K, 0.3, 128)
    depth, _ = sphere_depth(center, 0.07, window.K_crop(K), 128, 128)
    crop = finish_crop(window, K, depth, depth > 0)
    pts = (pixel_rays(crop.K_crop, 128, 128) * depth[..., None])[crop.mask]
    lo, hi = pts.min(0), pts.max(0)
    mid = (lo + hi) / 2
    direct = (pts - mid) / np.abs(pts - mid).max(0)
    direct[:, 2] *= -1
    np.testing.assert_allclose(crop.vdnoc[crop.mask], direct, atol=1e-5)
    assert np.isclose(crop.vdnoc[crop.mask].max(0), 1, atol=1e-5).all()
    assert (crop.vdnoc[~crop.mask] == 0).all()
    # Nearer is positive: the sphere's front (smallest depth) has the largest VD-NOC z.
    nearest = np.argmin(pts[:, 2])
    assert crop.vdnoc[crop.mask][nearest, 2] == crop.vdnoc[crop.mask][:, 2].max()


def test_vdnoc_round_trip():
    pts = np.random.default_rng(0).normal(size=(50, 3)) + [0, 0, 2]
    c, e = vdnoc_normalisation(pts)
    np.testing.assert_allclose(from_vdnoc(to_vdnoc(pts, c, e), c, e), pts, atol=1e-12)


def full_sphere_image(radius=0.08, z=1.1):
    depth, _ = sphere_depth(np.array([0.05, 0.02, z]), radius, K, 480, 640)
    return depth, depth > 0


def test_preprocess_centres_the_crop_on_the_mask_centroid():
    depth, mask = full_sphere_image()
    crop = preprocess(depth, mask, K)
    rays = pixel_rays(K, 480, 640)[mask] * depth[mask][:, None]
    centroid = rays.mean(0)
    uv = K @ centroid
    w = crop.window
    np.testing.assert_allclose([w.x0 + w.w / 2, w.y0 + w.h / 2], uv[:2] / uv[2], atol=1e-9)
    assert np.isclose(w.w, 0.3 * K[0, 0] / centroid[2])
    assert crop.normals.shape == (128, 128, 3) and crop.mask.sum() > 1000


def test_preprocess_accepts_uint16_millimetres_and_nan_holes():
    depth, mask = full_sphere_image()
    metres = preprocess(np.round(depth * 1000) / 1000, mask, K)
    millimetres = preprocess(np.round(depth * 1000).astype(np.uint16), mask, K)
    np.testing.assert_allclose(metres.normals, millimetres.normals, atol=1e-5)
    holey = depth.copy()
    holey[240, 300:310] = np.nan
    assert np.isfinite(preprocess(holey, mask, K).normals).all()


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda d, m: (d, np.zeros_like(m)), "empty"),
        (lambda d, m: (d, np.pad(np.ones((2, 2), bool), ((0, 478), (0, 638)))), "pixels"),
        (lambda d, m: (np.full_like(d, np.nan), m), "all zero or NaN"),
        (lambda d, m: (np.zeros_like(d), m), "all zero or NaN"),
        (lambda d, m: (d, m[:-1]), "does not match"),
        # Units, by the object's depth range: float millimetres are not metres (1.1 km away).
        (lambda d, m: (d * 1000, m), "looks like millimetres: pass metres"),
        (lambda d, m: (d * 1e6, m), "check its units"),
        (lambda d, m: (d / 100, m), "check its units"),
        (lambda d, m: (np.round(d).astype(np.uint16), m), "integer depth is read as millimetres"),
        # Not real-valued: the mask passed as depth was read as 1 m.
        (lambda d, m: (m, m), r"holds booleans \(is it a mask\?\)"),
        (lambda d, m: (d.astype(np.complex64), m), "holds complex numbers"),
        (lambda d, m: (d.astype("datetime64[s]").astype("timedelta64[s]"), m), "timedelta64"),
    ],
)
def test_bad_input_gets_a_clear_error(change, message):
    depth, mask = full_sphere_image()
    depth, mask = change(depth, mask)
    with pytest.raises(PreprocessError, match=message):
        preprocess(depth, mask, K)


def test_depth_at_the_ends_of_a_cameras_range_is_accepted():
    """The range check is on the object's median depth: a sphere 0.15 m and one 9 m away (float
    metres) are legal views, as are a few stray far pixels on a near object's mask."""
    for z, radius in ((0.15, 0.05), (9.0, 0.1)):
        depth, mask = full_sphere_image(radius=radius, z=z)
        assert preprocess(depth, mask, K).mask.sum() > 100
    depth, mask = full_sphere_image()
    depth[mask.nonzero()[0][:5], mask.nonzero()[1][:5]] = 50.0
    assert preprocess(depth, mask, K).mask.sum() > 100


def test_missing_intrinsics_is_a_clear_error():
    depth, mask = full_sphere_image()
    with pytest.raises(PreprocessError, match="intrinsics"):
        preprocess(depth, mask, None)
    with pytest.raises(PreprocessError, match="intrinsics"):
        preprocess(depth, mask, np.zeros((3, 3)))


def test_a_camera_that_puts_the_object_out_of_range_is_refused():
    """A principal point outside the image, or one at its corner with a 10 px
    focal length (the object then lies ~20 m to the side of a 0.5 m depth), is refused naming
    the intrinsics; the same image with its own camera is accepted."""
    depth, mask = full_sphere_image()
    fx, fy, cx, cy = HSR_HEAD.fx, HSR_HEAD.fy, HSR_HEAD.cx, HSR_HEAD.cy
    for bad in ((fx, fy, 31530, 23304), (fx, fy, -1, cy), (fx, fy, cx, 481)):
        with pytest.raises(PreprocessError, match="principal point .* lies outside the 640 x 480"):
            preprocess(depth, mask, bad)
    with pytest.raises(PreprocessError, match="m from the camera, beyond a depth camera's"):
        preprocess(depth, mask, (10, 10, 0, 0))
    assert preprocess(depth, mask, (fx, fy, 0, 0)).mask.sum() > 100  # a corner: still inside
    assert preprocess(depth, mask, (fx, fy, 640, 480)).mask.sum() > 100
