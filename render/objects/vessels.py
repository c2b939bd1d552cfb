"""Open vessels of revolution of the procedural library: cup and bowl."""

from __future__ import annotations

import numpy as np
import trimesh

from render.objects.builder import ClassBuilder, uniform
from render.objects.shapes import Params, revolve, vessel_profiles


def tapered_outer(
    bottom_radius: float, top_radius: float, height: float, chamfer: float
) -> np.ndarray:
    """Outer (r, z) profile of a straight tapered vessel with a chamfered foot edge."""
    return np.array(
        [(0.0, 0.0), (bottom_radius - chamfer, 0.0), (bottom_radius, chamfer), (top_radius, height)]
    )


def _cup_params(rng: np.random.Generator, spread: np.ndarray) -> Params:
    """The taper (bottom to rim radius) and the wall's bulge (outwards, or inwards if negative,
    at mid height, relative to the rim radius) follow the instance's `spread`."""
    top = uniform(rng, 0.03, 0.05)
    return {
        "rim_radius": top,
        "bottom_radius": top * (0.6 + 0.3 * spread[0]),
        "bulge": -0.06 + 0.16 * spread[1],
        "height": uniform(rng, 0.06, 0.12),
        "wall_thickness": uniform(rng, 0.003, 0.005),
        "bottom_thickness": uniform(rng, 0.005, 0.009),
    }


def cup_outer(p: Params) -> np.ndarray:
    """Outer (r, z) profile of a cup (metres): chamfered foot, then the tapered wall bowed by
    `bulge` times the rim radius times sin(pi u), u the fraction of the height."""
    straight = tapered_outer(p["bottom_radius"], p["rim_radius"], p["height"], chamfer=0.002)
    foot, rim = straight[2], straight[3]
    u = np.linspace(0.0, 1.0, 33)
    wall = foot + u[:, None] * (rim - foot)
    wall[:, 0] += p["bulge"] * p["rim_radius"] * np.sin(np.pi * u)
    return np.vstack([straight[:2], wall])


def _cup_mesh(p: Params, spacing: float) -> trimesh.Trimesh:
    wall, _ = vessel_profiles(cup_outer(p), p["wall_thickness"], p["bottom_thickness"])
    return revolve(wall, spacing)


def _bowl_outer(p: Params) -> np.ndarray:
    """Outer profile of a bowl: optional foot ring, then a quarter superellipse (exponent
    `profile_exponent`: 2 an ellipse, below it more conical, above it boxier) up to the rim."""
    big, base, h, foot = p["rim_radius"], p["base_radius"], p["height"], p["foot_height"]
    theta = np.linspace(0.0, np.pi / 2.0, 48)
    power = 2.0 / p["profile_exponent"]
    curve = np.column_stack(
        [
            base + (big - base) * np.sin(theta) ** power,
            foot + (h - foot) * (1.0 - np.cos(theta) ** power),
        ]
    )
    if foot > 0.0:
        width = p["foot_width"]
        start = [(0.0, foot), (base - width, foot), (base - width, 0.0), (base - 0.3 * foot, 0.0)]
    else:
        start = [(0.0, 0.0)]
    return np.vstack([start, curve])


def _bowl_params(rng: np.random.Generator, spread: np.ndarray) -> Params:
    """Base radius (relative) and profile exponent follow the instance's `spread` point."""
    big = uniform(rng, 0.06, 0.11)
    foot = bool(rng.random() < 0.5)
    return {
        "rim_radius": big,
        "height": uniform(rng, 0.04, min(0.075, 0.7 * big)),
        "base_radius": big * (0.3 + 0.3 * spread[0]),
        "profile_exponent": 1.5 + 1.5 * spread[1],
        "wall_thickness": uniform(rng, 0.003, 0.006),
        "bottom_thickness": uniform(rng, 0.005, 0.008),
        "foot_height": uniform(rng, 0.004, 0.008) if foot else 0.0,
        "foot_width": uniform(rng, 0.003, 0.006) if foot else 0.0,
    }


def _bowl_mesh(p: Params, spacing: float) -> trimesh.Trimesh:
    wall, _ = vessel_profiles(_bowl_outer(p), p["wall_thickness"], p["bottom_thickness"])
    return revolve(wall, spacing)


CLASSES: dict[str, ClassBuilder] = {
    "bowl": ClassBuilder(_bowl_params, _bowl_mesh, "cylindrical"),
    "cup": ClassBuilder(_cup_params, _cup_mesh, "cylindrical"),
}
