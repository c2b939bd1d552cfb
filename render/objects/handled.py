"""Vessels with a handle ring of the procedural library: mug and pitcher (with a spout)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import trimesh

from render.objects.builder import ClassBuilder, uniform, unspread
from render.objects.shapes import (
    Params,
    difference,
    hull,
    revolve,
    torus_handle,
    union,
    vessel_profiles,
)
from render.objects.vessels import tapered_outer


def _handle_params(
    rng: np.random.Generator,
    wall_x: Callable[[float], float],
    height: float,
    floor: float,
    center_fraction: tuple[float, float],
    major: tuple[float, float],
    half_thickness: tuple[float, float],
    half_width: tuple[float, float],
    gap: tuple[float, float],
) -> Params:
    """Handle ring parameters: a ring in the xz plane on +x whose inner side stands `gap` off the
    wall (outer radius `wall_x(z)`) at its centre height, fitted between `floor` and the rim."""
    thick = uniform(rng, *half_thickness)
    center_z = height * uniform(rng, *center_fraction)
    upper = min(major[1], height - center_z - thick - 0.008, center_z - thick - floor - 0.005)
    radius = uniform(rng, min(major[0], upper), upper)
    clearance = uniform(rng, *gap)
    return {
        "handle_center_x": wall_x(center_z) + clearance - radius + thick,
        "handle_center_z": center_z,
        "handle_major_radius": radius,
        "handle_half_thickness": thick,
        "handle_half_width": uniform(rng, *half_width),
        "handle_gap": clearance,
    }


def _mug_params(rng: np.random.Generator) -> Params:
    top = uniform(rng, 0.036, 0.046)
    bottom = top * uniform(rng, 0.88, 1.0)
    height = uniform(rng, 0.08, 0.11)
    params = {
        "rim_radius": top,
        "bottom_radius": bottom,
        "height": height,
        "wall_thickness": uniform(rng, 0.003, 0.005),
        "bottom_thickness": uniform(rng, 0.006, 0.009),
    }
    params.update(
        _handle_params(
            rng,
            lambda z: bottom + (top - bottom) * z / height,
            height,
            params["bottom_thickness"],
            center_fraction=(0.47, 0.53),
            major=(0.018, 0.03),
            half_thickness=(0.004, 0.0055),
            half_width=(0.005, 0.008),
            gap=(0.015, 0.02),
        )
    )
    return params


def _handle_ring(p: Params, spacing: float) -> trimesh.Trimesh:
    return torus_handle(
        p["handle_center_x"],
        p["handle_center_z"],
        p["handle_major_radius"],
        p["handle_half_thickness"],
        p["handle_half_width"],
        spacing,
    )


def _vessel_with_handle(
    p: Params,
    outer: np.ndarray,
    extras: list[trimesh.Trimesh],
    cuts: list[trimesh.Trimesh],
    spacing: float,
) -> trimesh.Trimesh:
    """(outer solid + handle + extras) minus cavity minus cuts: one watertight solid."""
    _, cavity = vessel_profiles(outer, p["wall_thickness"], p["bottom_thickness"])
    solid = revolve(np.vstack([outer, [(0.0, outer[-1, 1])]]), spacing)
    body = union([solid, _handle_ring(p, spacing), *extras])
    return difference([body, revolve(cavity, spacing), *cuts])


def _mug_mesh(p: Params, spacing: float) -> trimesh.Trimesh:
    outer = tapered_outer(p["bottom_radius"], p["rim_radius"], p["height"], chamfer=0.002)
    return _vessel_with_handle(p, outer, [], [], spacing)


def _pitcher_wall(p: Params, z: np.ndarray | float) -> np.ndarray | float:
    """Outer radius of the pitcher body at height z (metres): taper plus a bulge."""
    u = np.asarray(z) / p["height"]
    return (
        p["bottom_radius"]
        + (p["rim_radius"] - p["bottom_radius"]) * u
        + p["bulge"] * np.sin(np.pi * u)
    )


def _pitcher_params(rng: np.random.Generator) -> Params:
    bottom = uniform(rng, 0.05, 0.066)
    height = uniform(rng, 0.16, 0.23)
    params: Params = {
        "bottom_radius": bottom,
        "rim_radius": bottom * uniform(rng, 0.75, 0.95),
        "bulge": uniform(rng, 0.0, 0.01),
        "height": height,
        "wall_thickness": uniform(rng, 0.003, 0.005),
        "bottom_thickness": uniform(rng, 0.006, 0.009),
    }
    params.update(
        _handle_params(
            rng,
            lambda z: float(_pitcher_wall(params, z)),
            height,
            params["bottom_thickness"],
            center_fraction=(0.5, 0.6),
            major=(0.035, 0.06),
            half_thickness=(0.005, 0.007),
            half_width=(0.008, 0.012),
            gap=(0.02, 0.03),
        )
    )
    spout = bool(rng.random() < 0.7)
    params.update(
        {
            "spout": spout,
            "spout_length": uniform(rng, 0.015, 0.03) if spout else 0.0,
            "spout_width": uniform(rng, 0.03, 0.05) if spout else 0.0,
            "spout_depth": uniform(rng, 0.02, 0.03) if spout else 0.0,
            "spout_rise": uniform(rng, 0.005, 0.012) if spout else 0.0,
        }
    )
    return params


def _spout_solids(p: Params, spacing: float) -> tuple[trimesh.Trimesh, trimesh.Trimesh]:
    """(V-shaped spout wedge on -x at the rim, groove that hollows it into an open channel).

    The wedge's V cross-section (top width, depth below its top edge, top height) varies
    linearly from just inside the rim to the tip; the groove is the same V offset inwards by the
    wall thickness, open upwards, and continued past both ends so that it opens into the cavity
    and through the tip.
    """
    rim, h, wall = p["rim_radius"], p["height"], p["wall_thickness"]
    inner_x, tip_x = -(rim - 2.0 * wall), -(rim + p["spout_length"])
    width, depth, rise = p["spout_width"], p["spout_depth"], p["spout_rise"]
    half_angle = np.arctan2(0.5 * width, depth)
    open_top = h + rise + 0.03

    def section(t: float) -> tuple[float, float, float, float]:
        """(x, top height, half width at the top, depth) of the wedge at fraction t inner->tip."""
        return (
            inner_x + t * (tip_x - inner_x),
            h + t * rise,
            0.5 * width * (1.0 - 0.4 * t),
            depth * (1.0 - 0.5 * t),
        )

    wedge, groove = [], []
    for t in (0.0, 1.0):
        x, top, half, drop = section(t)
        wedge += [(x, -half, top), (x, half, top), (x, 0.0, top - drop)]
    reach = 0.01 / abs(tip_x - inner_x)
    for t in (-reach, 1.0 + reach):
        x, top, _, drop = section(t)
        bottom = top - drop + wall / np.sin(half_angle)
        half_open = (open_top - bottom) * np.tan(half_angle)
        groove += [(x, -half_open, open_top), (x, half_open, open_top), (x, 0.0, bottom)]
    return hull(np.array(wedge), spacing), hull(np.array(groove), spacing)


def _pitcher_mesh(p: Params, spacing: float) -> trimesh.Trimesh:
    z = np.linspace(0.002, p["height"], 48)
    outer = np.vstack(
        [
            [(0.0, 0.0), (_pitcher_wall(p, 0.0) - 0.002, 0.0)],
            np.column_stack([_pitcher_wall(p, z), z]),
        ]
    )
    extras, cuts = [], []
    if p["spout"]:
        wedge, groove = _spout_solids(p, spacing)
        extras, cuts = [wedge], [groove]
    return _vessel_with_handle(p, outer, extras, cuts, spacing)


CLASSES: dict[str, ClassBuilder] = {
    "mug": ClassBuilder(unspread(_mug_params), _mug_mesh, "none"),
    "pitcher": ClassBuilder(unspread(_pitcher_params), _pitcher_mesh, "none"),
}
