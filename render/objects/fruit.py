"""The fruit class of the procedural library: a bumped, tapered ellipsoid (shapes.blob)."""

from __future__ import annotations

import numpy as np

from render.objects.builder import ClassBuilder, uniform
from render.objects.shapes import Params, blob


def _fruit_params(rng: np.random.Generator, spread: np.ndarray) -> Params:
    """An ellipsoid with bumps, made egg- or pear-like (`taper`) and pointed or flattened at the
    poles (`pointedness`) along z, both following the instance's `spread`."""
    a = uniform(rng, 0.022, 0.045)
    count = 4
    axes = rng.normal(size=(count, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    weights = rng.dirichlet(np.ones(count))
    return {
        "semi_axes": [a, a * uniform(rng, 0.85, 1.1), min(0.05, a * uniform(rng, 0.8, 1.3))],
        "taper": -0.2 + 0.4 * spread[0],
        "pointedness": -0.1 + 0.22 * spread[1],
        "bump_amplitudes": (weights * uniform(rng, 0.02, 0.06)).tolist(),
        "bump_frequencies": rng.uniform(1.5, 3.5, count).tolist(),
        "bump_phases": rng.uniform(0.0, 2.0 * np.pi, count).tolist(),
        "bump_axes": axes.tolist(),
    }


CLASSES: dict[str, ClassBuilder] = {
    "fruit": ClassBuilder(_fruit_params, blob, "none"),
}
