"""The 3x3 stride-2 SAME max pool of the ResNet stem, with a gradient that scatters once.

XLA's gradient of ``nnx.max_pool`` on CPU (a reduce-window carrying index arrays) cost about
30 ms of a 300 ms training step of the small config; autodiff through the maximum of the nine
strided windows (:func:`dgcmjax.same_layers.max_pool_3x3_s2`) builds a chain of selects that
XLA fused with the stem's batch-norm backward into a 22 ms loop. Here the forward pass keeps the
index (int8, 0-8) of each output's first maximal window, and the backward pass routes each
output's cotangent to that one input: nine masked, stride-dilated pads summed (about 3 ms at the
stem's (100, 32, 32, 16), against 11 ms for the select chain, in isolation). Ties go to the first
window in row-major order, as in ``nnx.max_pool``'s ``select_and_scatter``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array, lax

from dgcmjax.same_layers import pool_windows, same_padding


def _forward(x: Array) -> tuple[Array, Array]:
    """(pooled (B, Ho, Wo, C), index (B, Ho, Wo, C) int8 of each output's first maximal window)."""
    windows = pool_windows(x, jnp)
    out = windows[0]
    index = jnp.zeros(out.shape, jnp.int8)
    for k, window in enumerate(windows[1:], start=1):
        larger = window > out
        out = jnp.where(larger, window, out)
        index = jnp.where(larger, jnp.int8(k), index)
    return out, index


@jax.custom_vjp
def max_pool_3x3_s2(x: Array) -> Array:
    """SAME 3x3 max pool of stride 2: (B, H, W, C) -> (B, ceil(H/2), ceil(W/2), C), padding
    counting as -inf (the values of :func:`dgcmjax.same_layers.max_pool_3x3_s2`)."""
    return _forward(x)[0]


def _max_pool_fwd(x: Array) -> tuple[Array, tuple[Array, Array]]:
    out, index = _forward(x)
    return out, (index, jnp.zeros((0,) + x.shape[1:], x.dtype))


def _max_pool_bwd(residuals: tuple[Array, Array], g: Array) -> tuple[Array]:
    index, like = residuals  # ``like``: an empty array carrying x's (H, W, C) and dtype
    H, W = like.shape[1:3]
    rows, cols = same_padding(H, 3, 2), same_padding(W, 3, 2)
    Hp, Wp = H + sum(rows), W + sum(cols)
    Ho, Wo = g.shape[1:3]
    zero = jnp.zeros((), g.dtype)
    total = jnp.zeros((g.shape[0], Hp, Wp, g.shape[3]), g.dtype)
    for a in range(3):
        for c in range(3):
            routed = jnp.where(index == 3 * a + c, g, zero)
            # output (i, j) came from padded (a + 2 i, c + 2 j): pad with one zero between pixels
            spread = (
                (0, 0, 0),
                (a, Hp - a - 2 * Ho + 1, 1),
                (c, Wp - c - 2 * Wo + 1, 1),
                (0, 0, 0),
            )
            total = total + lax.pad(routed, zero, spread)
    return (total[:, rows[0] : rows[0] + H, cols[0] : cols[0] + W],)


max_pool_3x3_s2.defvjp(_max_pool_fwd, _max_pool_bwd)
