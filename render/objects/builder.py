"""A procedural class's builder (parameter draw, mesh builder, symmetry) and the draws' helpers."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import trimesh

from render.objects.shapes import Params


def uniform(rng: np.random.Generator, low: float, high: float) -> float:
    """One float drawn uniformly from [low, high)."""
    return float(rng.uniform(low, high))


def unspread(
    draw: Callable[[np.random.Generator], Params],
) -> Callable[[np.random.Generator, np.ndarray], Params]:
    """A parameter draw that does not use the instance's spread point."""
    return lambda rng, _spread: draw(rng)


@dataclass(frozen=True)
class ClassBuilder:
    """A procedural class: how its shape parameters are drawn and its mesh built."""

    draw: Callable[[np.random.Generator, np.ndarray], Params]  # (rng, instance_spread) -> params
    build: Callable[[Params, float], trimesh.Trimesh]
    symmetry: str
