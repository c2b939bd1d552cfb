"""XLA's SAME padding rules, the sub-pixel taps of its transposed convolutions, and the max pool,
shared by the Flax model and the numpy path.

JAX-free (the numpy inference path imports it); array functions take their array module ``xp``
(``numpy`` or ``jax.numpy``), so both paths run the same code.
"""

from __future__ import annotations

from types import ModuleType
from typing import Any

import numpy as np


def same_padding(size: int, kernel: int, stride: int) -> tuple[int, int]:
    """XLA's SAME padding (before, after) of one axis of ``size`` pixels: the output has
    ``ceil(size / stride)`` pixels and the smaller half of the padding comes first."""
    out = -(-size // stride)
    total = max((out - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2


def transpose_same_pad_before(kernel: int, stride: int) -> int:
    """Zeros before the stride-dilated input in ``lax.conv_transpose(..., padding="SAME")``.

    Output pixel o of that transposed convolution sums ``x[m] * kernel[t]`` over
    ``o + t - pad_before = stride * m`` (kernel not flipped); the output has ``stride * n`` pixels.
    """
    return kernel - 1 if stride > kernel - 1 else -(-(kernel + stride - 2) // 2)


def subpixel_taps(kernel: int, stride: int) -> tuple[np.ndarray, int]:
    """Which kernel tap serves each output phase and input offset of a SAME transposed conv.

    Output pixel ``o = stride * p + r`` of ``lax.conv_transpose(x, w, (stride,), "SAME")`` is
    ``sum_d x[p + d] * w[taps[r, d - lo]]`` over input offsets ``d`` in ``[lo, lo + D)``, where
    tap index ``kernel`` stands for a zero tap. Returns ``(taps (stride, D) int, lo)``.
    """
    pad = transpose_same_pad_before(kernel, stride)
    pairs = [
        (r, (r + t - pad) // stride, t)
        for r in range(stride)
        for t in range(kernel)
        if (r + t - pad) % stride == 0
    ]
    lo = min(d for _, d, _ in pairs)
    hi = max(d for _, d, _ in pairs)
    taps = np.full((stride, hi - lo + 1), kernel)
    for r, d, t in pairs:
        taps[r, d - lo] = t
    return taps, lo


def pool_windows(x: Any, xp: ModuleType) -> list[Any]:
    """The nine (B, ceil(H/2), ceil(W/2), C) strided views of (B, H, W, C) ``x``, padded SAME with
    -inf, whose elementwise maximum is the 3x3 stride-2 max pool; kernel offsets (a, c) in
    row-major order (view ``3 * a + c`` starts at padded row a, column c)."""
    H, W = x.shape[1:3]
    rows, cols = same_padding(H, 3, 2), same_padding(W, 3, 2)
    padded = xp.pad(x, ((0, 0), rows, cols, (0, 0)), constant_values=-xp.inf)
    Ho, Wo = -(-H // 2), -(-W // 2)
    return [padded[:, a : a + 2 * Ho : 2, c : c + 2 * Wo : 2] for a in range(3) for c in range(3)]


def max_pool_3x3_s2(x: Any, xp: ModuleType) -> Any:
    """SAME 3x3 max pool of stride 2, padding counting as -inf: (B, H, W, C) -> (B, ceil(H/2),
    ceil(W/2), C), as the maximum of the nine :func:`pool_windows`. (The Flax model trains
    through :func:`dgcmjax.network.pooling.max_pool_3x3_s2`, the same values with a cheaper gradient.)"""
    windows = pool_windows(x, xp)
    out = windows[0]
    for window in windows[1:]:
        out = xp.maximum(out, window)
    return out
