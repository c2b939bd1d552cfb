"""A rendered sample's stored bytes in one compiled call (data generation's post-render work).

:func:`sample_record` does in one sweep over the object's box what :func:`render.preprocess.
finish_crop` (normals, VD-NOC normalisation), :func:`render.kernels.visible_points` and the
shard encoding (render.shards) do in a dozen passes with full-image temporaries: for a depth
crop whose object mask is ``depth > 0`` (rendered and quantised), the same numbers, bit for bit.
tests/test_kernels.py checks it against that unfused path.

Layout (render.shards ``FORMAT`` 1): mask bits (``np.packbits`` order), the depth of the M mask
pixels in units of ``resolution`` (uint16 little-endian), their normals x 127 (int8 x 3), pixels
in row-major order; then the visible surface points' bits (``np.packbits`` order).
"""

from __future__ import annotations

import numba
import numpy as np

from render.kernels import box_normal, pixel_rays_xy, smoothed_depth, visible_points

# As render.kernels: no fast-math, so the arithmetic is exactly the unfused kernels'.
_jit = numba.njit(cache=True, nogil=True, fastmath=False)


@_jit
def mask_summary(depth: np.ndarray, xs: np.ndarray, ys: np.ndarray):
    """Count, box ``(r0, r1, c0, c1)`` (half-open) and VD-NOC centre (3,) and extent (3,) of the
    pixels with ``depth > 0`` whose rays are ``(xs[j], ys[i], 1)`` (:func:`pixel_rays_xy` of the
    whole image), as :func:`render.kernels.vdnoc_normalisation` and ``mask_bbox``."""
    h, w = depth.shape
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    r0, r1, c0, c1 = h, -1, w, -1
    count = 0
    for i in range(h):
        for j in range(w):
            if depth[i, j] > 0:
                count += 1
                r0, r1, c0, c1 = min(r0, i), max(r1, i), min(c0, j), max(c1, j)
                z = np.float64(depth[i, j])
                p = (xs[j] * z, ys[i] * z, z)  # = pixel_point(i, j, z, ...), a division less
                for r in range(3):
                    lo[r] = min(lo[r], p[r])
                    hi[r] = max(hi[r], p[r])
    return count, (r0, r1 + 1, c0, c1 + 1), (hi + lo) / 2, np.maximum((hi - lo) / 2, 1e-6)


@_jit
def sample_record(
    depth: np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    sigma: float,
    radius: int,
    resolution: float,
    points: np.ndarray,
    point_normals: np.ndarray,
    tolerance: float,
):
    """The stored bytes of a (S, S) float32 depth crop (metres, mask ``depth > 0``) seen through
    ``fx, fy, cx, cy`` and of its object's camera-frame surface points (N, 3) with normals (N, 3).

    Normals as ``surface_normals(depth, depth > 0, ..., sigma, radius)``; visibility is
    :func:`render.kernels.visible_points` ``(points, point_normals, depth, ..., tolerance)``.

    Returns:
        bytes (uint8 array, layout above), VD-NOC centre (3,) and extent (3,) of the mask's
        points, the mask's pixel count M and the visible count.
    """
    h, w = depth.shape
    xs, ys = pixel_rays_xy(0, h, 0, w, fx, fy, cx, cy)
    count, box, center, extent = mask_summary(depth, xs, ys)
    n_mask = (h * w + 7) // 8
    n_points = points.shape[0]
    out = np.zeros(n_mask + 5 * count + (n_points + 7) // 8, dtype=np.uint8)
    if count:
        pad = radius + 2
        r0, r1 = max(box[0] - pad, 0), min(box[1] + pad, h)
        c0, c1 = max(box[2] - pad, 0), min(box[3] + pad, w)
        z = smoothed_depth(depth, depth > 0, sigma, radius, r0, r1, c0, c1)
        k = 0
        for i in range(box[0], box[1]):
            for j in range(box[2], box[3]):
                if depth[i, j] <= 0:
                    continue
                bit = i * w + j
                out[bit >> 3] |= np.uint8(128 >> (bit & 7))
                q = min(max(round(depth[i, j] / resolution), 1), 65535)
                out[n_mask + 2 * k] = q & 255
                out[n_mask + 2 * k + 1] = q >> 8
                normal = box_normal(z, i - r0, j - c0, xs[j], ys[i], fx, fy)
                for c in range(3):
                    stored = np.float32(normal[c])  # the float32 normal image's value
                    out[n_mask + 2 * count + 3 * k + c] = np.uint8(
                        np.int8(round(stored * 127.0)) & 255
                    )
                k += 1
    tail = n_mask + 5 * count
    seen = visible_points(points, point_normals, depth, fx, fy, cx, cy, tolerance)
    visible = 0
    for k in range(n_points):
        if seen[k]:
            out[tail + (k >> 3)] |= np.uint8(128 >> (k & 7))
            visible += 1
    return out, center, extent, count, visible
