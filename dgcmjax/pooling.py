"""The 3x3 stride-2 SAME max pool of the ResNet stem, with a gradient that scatters once.

XLA's gradient of ``nnx.max_pool`` on CPU (a reduce-window carrying index arrays) cost about
30 ms of a 300 ms training step of the small config; autodiff through the maximum of the nine
strided windows (:func:`dgcmjax.same_layers.max_pool_3x3_s2`) builds a chain of selects that
XLA fused with the stem's batch-norm backward into a 22 ms loop. Here the forward pass keeps the
index (int8, 0-8) of each output's first maximal window, and the backward pass routes each
output's cotangent to that one input, through the transpose of the nine window slices (about 3 ms
at the stem's (100, 32, 32, 16), against 11 ms for the select chain, in isolation). Ties go to the first
window in row-major order, as in ``nnx.max_pool``'s ``select_and_scatter``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import Array

from dgcmjax.same_layers import pool_windows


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
    zero = jnp.zeros((g.shape[0],) + like.shape[1:], g.dtype)
    # the windows are a pad and nine strided slices: their transpose spreads each window's
    # cotangent back onto the pixels it was read from
    _, spread = jax.vjp(lambda x: pool_windows(x, jnp), zero)
    return spread([jnp.where(index == k, g, 0.0) for k in range(9)])


max_pool_3x3_s2.defvjp(_max_pool_fwd, _max_pool_bwd)
