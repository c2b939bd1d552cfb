"""Concatenation and splitting along the batch axis, group by group.

A batch sharded over D devices is D contiguous blocks of rows. ``jnp.concatenate([a, b])`` of two
such batches puts all of ``a`` first, so most of its rows change device: XLA moves them with
collective permutes and all-to-alls. With ``groups = D`` these functions concatenate and split
inside every block instead (block d of the result holds block d of each input), so no row
leaves its device. With ``groups = 1`` they are ``jnp.concatenate`` and ``jnp.split``; a batch's
row order is all they change, never a sum or mean over rows.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp

Array = jax.Array


def concat(arrays: Sequence[Array], groups: int = 1) -> Array:
    """(sum n_k, ...) rows of ``arrays`` (n_k, ...), block by block over ``groups`` blocks."""
    if groups == 1:
        return jnp.concatenate(arrays, axis=0)
    blocks = [a.reshape(groups, a.shape[0] // groups, *a.shape[1:]) for a in arrays]
    joined = jnp.concatenate(blocks, axis=1)
    return joined.reshape(-1, *joined.shape[2:])


def split(x: Array, sizes: Sequence[int], groups: int = 1) -> list[Array]:
    """The inverse of :func:`concat`: arrays of ``sizes`` rows (each divisible by ``groups``)."""
    if groups == 1:
        edges = [sum(sizes[:k]) for k in range(1, len(sizes))]
        return jnp.split(x, edges, axis=0)
    blocks = x.reshape(groups, x.shape[0] // groups, *x.shape[1:])
    per_group = [n // groups for n in sizes]
    edges = [sum(per_group[:k]) for k in range(1, len(per_group))]
    return [b.reshape(-1, *b.shape[2:]) for b in jnp.split(blocks, edges, axis=1)]


def head(x: Array, rows: int, groups: int = 1) -> Array:
    """The first ``rows`` of x's rows, taken as ``rows / groups`` from the start of each block."""
    return split(x, [rows, x.shape[0] - rows], groups)[0]
