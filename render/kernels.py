"""Compiled per-pixel kernels of the preprocessing (numba, no JAX): one pass each, no temporaries.

Rendering a 128 x 128 depth crop takes well under a millisecond here, so the per-pixel numpy work
around it (a dozen full-image passes) would dominate data generation. These loops do the same
arithmetic as their docstrings state, in a single sweep over the object's bounding box.
``render.preprocess`` wraps them, and ``render.packing`` fuses data generation's post-render
passes out of the same pieces (:func:`box_normal`, :func:`smoothed_depth`); tests check them
against analytic answers and independent numpy code. Compiled code is cached next to this file
on first use. No fast-math: results are bit for bit those of the stated IEEE arithmetic.

Intrinsics are passed as ``fx, fy, cx, cy`` (pixels) with pixel centres at ``+0.5``.
"""

from __future__ import annotations

import math

import numba
import numpy as np

_jit = numba.njit(cache=True, nogil=True, fastmath=False)


@_jit
def pixel_point(i: int, j: int, z: float, fx: float, fy: float, cx: float, cy: float):
    """Camera-frame point (x, y, z) of pixel row ``i``, column ``j`` at depth ``z``."""
    return (j + 0.5 - cx) / fx * z, (i + 0.5 - cy) / fy * z, z


@_jit
def mask_bbox(mask: np.ndarray, pad: int) -> tuple[int, int, int, int]:
    """Rows [r0, r1) and columns [c0, c1) of the mask's bounding box grown by ``pad``."""
    h, w = mask.shape
    r0, r1, c0, c1 = h, -1, w, -1
    for i in range(h):
        for j in range(w):
            if mask[i, j]:
                r0 = min(r0, i)
                r1 = max(r1, i)
                c0 = min(c0, j)
                c1 = max(c1, j)
    if r1 < 0:
        return 0, 0, 0, 0
    return max(r0 - pad, 0), min(r1 + pad + 1, h), max(c0 - pad, 0), min(c1 + pad + 1, w)


@_jit
def gaussian_taps(sigma: float, radius: int) -> np.ndarray:
    taps = np.empty(2 * radius + 1, dtype=np.float32)
    total = 0.0
    for k in range(-radius, radius + 1):
        taps[k + radius] = math.exp(-0.5 * (k / sigma) ** 2)
        total += taps[k + radius]
    for k in range(2 * radius + 1):
        taps[k] /= total
    return taps


@_jit
def smoothed_depth(
    depth: np.ndarray,
    valid: np.ndarray,
    sigma: float,
    radius: int,
    r0: int,
    r1: int,
    c0: int,
    c1: int,
) -> np.ndarray:
    """Normalised convolution ``G*(z v) / G*v`` over rows r0:r1, cols c0:c1 (0 where G*v ~ 0).

    ``G`` is a separable Gaussian of ``sigma`` pixels truncated at ``radius``, zero outside the
    image (as ``scipy.ndimage.gaussian_filter(mode='constant', truncate=radius/sigma)``).
    """
    h, w = depth.shape
    taps = gaussian_taps(sigma, radius)
    # Zero-padded copies of z*v and v around the box, so the tap loops need no bounds checks.
    pr0, pc0 = r0 - 2 * radius, c0 - radius
    ph, pw = r1 - r0 + 4 * radius, c1 - c0 + 2 * radius
    zv = np.zeros((ph, pw), dtype=np.float32)
    vv = np.zeros((ph, pw), dtype=np.float32)
    for i in range(max(pr0, 0), min(pr0 + ph, h)):
        for j in range(max(pc0, 0), min(pc0 + pw, w)):
            if valid[i, j]:
                zv[i - pr0, j - pc0] = depth[i, j]
                vv[i - pr0, j - pc0] = 1.0
    bw = c1 - c0
    rows_h = r1 - r0 + 2 * radius  # rows the vertical pass reads
    # Tap loops outside, pixel loops inside, over one row each: the inner loops vectorise (a
    # pixel's sum still adds its taps in order, so the floats are the scalar loop's).
    num_h = np.zeros((rows_h, bw), dtype=np.float32)
    den_h = np.zeros((rows_h, bw), dtype=np.float32)
    for i in range(rows_h):
        num, den, z_row, v_row = num_h[i], den_h[i], zv[i + radius], vv[i + radius]
        for k in range(2 * radius + 1):
            t = taps[k]
            for j in range(bw):
                num[j] += t * z_row[j + k]
            for j in range(bw):
                den[j] += t * v_row[j + k]
    num_v = np.zeros((r1 - r0, bw), dtype=np.float32)
    den_v = np.zeros((r1 - r0, bw), dtype=np.float32)
    for i in range(r1 - r0):
        num, den = num_v[i], den_v[i]
        for k in range(2 * radius + 1):
            t, num_row, den_row = taps[k], num_h[i + k], den_h[i + k]
            for j in range(bw):
                num[j] += t * num_row[j]
            for j in range(bw):
                den[j] += t * den_row[j]
    out = np.zeros((r1 - r0, bw), dtype=np.float32)
    for i in range(r1 - r0):
        for j in range(bw):
            if den_v[i, j] > 1e-4:
                out[i, j] = num_v[i, j] / den_v[i, j]
    return out


@_jit
def pixel_rays_xy(
    r0: int, r1: int, c0: int, c1: int, fx: float, fy: float, cx: float, cy: float
) -> tuple[np.ndarray, np.ndarray]:
    """Ray slopes through the pixel centres of columns c0:c1, ``x = (j + 0.5 - cx) / fx``, and
    of rows r0:r1, ``y = (i + 0.5 - cy) / fy`` (the ray of pixel (i, j) is ``(x_j, y_i, 1)``)."""
    xs = np.empty(c1 - c0)
    ys = np.empty(r1 - r0)
    for j in range(c0, c1):
        xs[j - c0] = (j + 0.5 - cx) / fx
    for i in range(r0, r1):
        ys[i - r0] = (i + 0.5 - cy) / fy
    return xs, ys


@_jit
def box_normal(
    z: np.ndarray, a: int, b: int, x: float, y: float, fx: float, fy: float
) -> tuple[float, float, float]:
    """Unit normal (x, y, z) at box pixel (a, b) of smoothed depth ``z`` (bh, bw) float32, whose
    ray is ``(x, y, 1)`` (:func:`pixel_rays_xy`), as :func:`surface_normals` defines it;
    (0, 0, 0) when degenerate."""
    bh, bw = z.shape
    if bw == 1:
        z_u = 0.0
    elif b == 0:
        z_u = z[a, 1] - z[a, 0]
    elif b == bw - 1:
        z_u = z[a, b] - z[a, b - 1]
    else:
        z_u = 0.5 * (z[a, b + 1] - z[a, b - 1])
    if bh == 1:
        z_v = 0.0
    elif a == 0:
        z_v = z[1, b] - z[0, b]
    elif a == bh - 1:
        z_v = z[a, b] - z[a - 1, b]
    else:
        z_v = 0.5 * (z[a + 1, b] - z[a - 1, b])
    n_x = fx * z_u
    n_y = fy * z_v
    n_z = -(z[a, b] + n_x * x + n_y * y)
    norm = math.sqrt(n_x * n_x + n_y * n_y + n_z * n_z)
    if norm > 1e-12:
        return n_x / norm, n_y / norm, n_z / norm
    return 0.0, 0.0, 0.0


@_jit
def surface_normals(
    depth: np.ndarray,
    mask: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    sigma: float,
    radius: int,
) -> np.ndarray:
    """(H, W, 3) float32 unit normals facing the camera on ``mask & depth > 0``, else 0.

    Depth is smoothed by :func:`smoothed_depth`; derivatives are central differences (one-sided
    at the box edge, as ``np.gradient``); with ``(x, y, 1)`` the pixel's ray,
    ``n ~ (fx z_u, fy z_v, -(z + fx x z_u + fy y z_v))`` (``dP/dv x dP/du`` for
    ``P = z (x, y, 1)``).
    """
    h, w = depth.shape
    valid = mask & (depth > 0)
    normals = np.zeros((h, w, 3), dtype=np.float32)
    r0, r1, c0, c1 = mask_bbox(valid, radius + 2)
    if r1 <= r0:
        return normals
    z = smoothed_depth(depth, valid, sigma, radius, r0, r1, c0, c1)
    xs, ys = pixel_rays_xy(r0, r1, c0, c1, fx, fy, cx, cy)
    for i in range(r0, r1):
        for j in range(c0, c1):
            if valid[i, j]:
                n_x, n_y, n_z = box_normal(z, i - r0, j - c0, xs[j - c0], ys[i - r0], fx, fy)
                normals[i, j, 0] = n_x
                normals[i, j, 1] = n_y
                normals[i, j, 2] = n_z
    return normals


@_jit
def masked_mean_point(
    depth: np.ndarray, mask: np.ndarray, fx: float, fy: float, cx: float, cy: float
):
    """Mean camera-frame point (3,) of the pixels of ``mask & depth > 0``, whether any of them
    touches the image border (then an object may extend beyond the image and the mean is
    partial), and their count."""
    h, w = depth.shape
    acc = np.zeros(3)
    n = 0
    border = False
    for i in range(h):
        for j in range(w):
            if mask[i, j] and depth[i, j] > 0:
                p = pixel_point(i, j, np.float64(depth[i, j]), fx, fy, cx, cy)
                for r in range(3):
                    acc[r] += p[r]
                n += 1
                border = border or i == 0 or j == 0 or i == h - 1 or j == w - 1
    return acc / max(n, 1), border, n


@_jit
def visible_points(
    points: np.ndarray,
    normals: np.ndarray,
    depth: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    tolerance: float,
) -> np.ndarray:
    """(N,) bool: camera-frame surface points (N, 3) with normals (N, 3) seen in ``depth``.

    A point is visible when it faces the camera (``n . p < 0``), projects inside the image onto
    a pixel with a return, and lies within ``tolerance`` metres of that pixel's depth.
    """
    h, w = depth.shape
    out = np.zeros(points.shape[0], dtype=np.bool_)
    for k in range(points.shape[0]):
        px, py, pz = points[k, 0], points[k, 1], points[k, 2]
        if pz <= 0 or normals[k, 0] * px + normals[k, 1] * py + normals[k, 2] * pz >= 0:
            continue
        u = math.floor(fx * px / pz + cx)
        v = math.floor(fy * py / pz + cy)
        if 0 <= u < w and 0 <= v < h:
            d = depth[v, u]
            out[k] = d > 0 and abs(pz - d) < tolerance
    return out


@_jit
def posed_surface(
    points: np.ndarray, normals: np.ndarray, R: np.ndarray, t: np.ndarray, scale: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Canonical surface points/normals (N, 3) -> camera frame after per-axis ``scale``, ``R, t``.

    Points ``R (s * p) + t``; normals ``R (n / s)`` renormalised (the inverse transpose of the
    scale).
    """
    n = points.shape[0]
    out_p = np.empty((n, 3), dtype=np.float64)
    out_n = np.empty((n, 3), dtype=np.float64)
    for k in range(n):
        sx, sy, sz = points[k, 0] * scale[0], points[k, 1] * scale[1], points[k, 2] * scale[2]
        mx, my, mz = normals[k, 0] / scale[0], normals[k, 1] / scale[1], normals[k, 2] / scale[2]
        norm = 0.0
        for r in range(3):
            out_p[k, r] = R[r, 0] * sx + R[r, 1] * sy + R[r, 2] * sz + t[r]
            out_n[k, r] = R[r, 0] * mx + R[r, 1] * my + R[r, 2] * mz
            norm += out_n[k, r] * out_n[k, r]
        norm = math.sqrt(norm)
        for r in range(3):
            out_n[k, r] /= norm
    return out_p, out_n


@_jit
def footprint_centroid(
    points: np.ndarray, normals: np.ndarray, f: float, cell_px: float, tolerance: float
) -> np.ndarray:
    """(3,) expected mean camera-frame point of a view's mask, from surface samples (N, 3).

    Samples that face the camera and survive a coarse z-buffer (cells of ``cell_px`` pixels at
    focal length ``f``; a sample counts if within ``tolerance`` metres of its cell's nearest) are
    weighted by the image area their equal surface patches cover, ``cos(incidence) r / z^3``.
    Exact for convex objects; the z-buffer removes most self-occluded samples of concave ones.
    """
    n = points.shape[0]
    u = np.empty(n)
    v = np.empty(n)
    front = np.zeros(n, dtype=np.bool_)
    u_lo, u_hi, v_lo, v_hi = np.inf, -np.inf, np.inf, -np.inf
    for k in range(n):
        px, py, pz = points[k, 0], points[k, 1], points[k, 2]
        if pz > 0 and normals[k, 0] * px + normals[k, 1] * py + normals[k, 2] * pz < 0:
            front[k] = True
            u[k] = f * px / pz / cell_px
            v[k] = f * py / pz / cell_px
            u_lo, u_hi = min(u_lo, u[k]), max(u_hi, u[k])
            v_lo, v_hi = min(v_lo, v[k]), max(v_hi, v[k])
    cols = int(u_hi - u_lo) + 1 if u_hi >= u_lo else 0
    rows = int(v_hi - v_lo) + 1 if v_hi >= v_lo else 0
    nearest = np.full((max(rows, 1), max(cols, 1)), np.inf)
    for k in range(n):
        if front[k]:
            i, j = int(v[k] - v_lo), int(u[k] - u_lo)
            nearest[i, j] = min(nearest[i, j], points[k, 2])
    acc = np.zeros(3)
    total = 0.0
    for k in range(n):
        if not front[k] or points[k, 2] > nearest[int(v[k] - v_lo), int(u[k] - u_lo)] + tolerance:
            continue
        px, py, pz = points[k, 0], points[k, 1], points[k, 2]
        r = math.sqrt(px * px + py * py + pz * pz)
        cos_incidence = -(normals[k, 0] * px + normals[k, 1] * py + normals[k, 2] * pz) / r
        weight = cos_incidence * r / (pz * pz * pz)
        for c in range(3):  # not ``acc += weight * points[k]``: that allocates per point
            acc[c] += weight * points[k, c]
        total += weight
    return acc / total


@_jit
def points_and_vdnoc(
    depth: np.ndarray, mask: np.ndarray, fx: float, fy: float, cx: float, cy: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Camera-frame points and VD-NOC (eq. 1) of the pixels of ``mask & depth > 0``.

    Returns:
        points (H, W, 3) float64 metres and vdnoc (H, W, 3) float32, both 0 off the mask;
        centre (3,) = (max + min) / 2 and extent (3,) = max |p - centre| = (max - min) / 2 per
        axis (at least 1e-6) of the mask's points. VD-NOC is ``(p - centre) / extent`` with z
        negated (nearer is positive).
    """
    h, w = depth.shape
    center, extent = vdnoc_normalisation(depth, mask, fx, fy, cx, cy)
    points = np.zeros((h, w, 3), dtype=np.float64)
    vdnoc = np.zeros((h, w, 3), dtype=np.float32)
    for i in range(h):
        for j in range(w):
            if mask[i, j] and depth[i, j] > 0:
                p = pixel_point(i, j, np.float64(depth[i, j]), fx, fy, cx, cy)
                for r in range(3):
                    points[i, j, r] = p[r]
                    v = (p[r] - center[r]) / extent[r]
                    vdnoc[i, j, r] = -v if r == 2 else v
    return points, vdnoc, center, extent


@_jit
def quantise_and_measure(
    depth: np.ndarray, step: float, fx: float, fy: float, cx: float, cy: float
):
    """Round ``depth`` in place to multiples of ``step`` (as it will be stored), then return the
    mean camera-frame point (3,) of the pixels with depth > 0, whether any of them touches the
    image border (then the object may extend beyond the image and the mean is partial), and
    their count."""
    h, w = depth.shape
    xs, ys = pixel_rays_xy(0, h, 0, w, fx, fy, cx, cy)
    acc = np.zeros(3)
    n = 0
    border = False
    for i in range(h):  # one sweep: as quantising every pixel, then masked_mean_point
        for j in range(w):
            if depth[i, j] > 0:
                depth[i, j] = np.float32(max(round(depth[i, j] / step), 1) * step)
                z = np.float64(depth[i, j])
                p = (xs[j] * z, ys[i] * z, z)  # = pixel_point(i, j, z, ...), a division less
                for r in range(3):
                    acc[r] += p[r]
                n += 1
                border = border or i == 0 or j == 0 or i == h - 1 or j == w - 1
    return acc / max(n, 1), border, n


@_jit
def vdnoc_normalisation(
    depth: np.ndarray, mask: np.ndarray, fx: float, fy: float, cx: float, cy: float
) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 1's centre (3,) and extent (3,) of the camera-frame points of ``mask & depth > 0``:
    the same numbers as :func:`points_and_vdnoc`, in one pass without images."""
    h, w = depth.shape
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    for i in range(h):
        for j in range(w):
            if mask[i, j] and depth[i, j] > 0:
                p = pixel_point(i, j, np.float64(depth[i, j]), fx, fy, cx, cy)
                for r in range(3):
                    lo[r] = min(lo[r], p[r])
                    hi[r] = max(hi[r], p[r])
    return (hi + lo) / 2, np.maximum((hi - lo) / 2, 1e-6)


@_jit
def metric_depth(raw: np.ndarray, c: float, d: float, far_cut: np.float32) -> np.ndarray:
    """(H, W) float32 metres of a bottom-up (H, W) float32 OpenGL depth read-back, top row first.

    ``z = float32(d / (raw + c))`` (reversed-Z window depth to metric, float64 arithmetic); 0
    where nothing was drawn (``raw <= 0``) or ``z >= far_cut``, as ``render.mjdepth`` defines it.
    """
    h, w = raw.shape
    out = np.empty((h, w), dtype=np.float32)
    for i in range(h):
        for j in range(w):
            r = raw[h - 1 - i, j]
            z = np.float32(d / (np.float64(r) + c))
            out[i, j] = 0.0 if r <= 0.0 or z >= far_cut else z
    return out
