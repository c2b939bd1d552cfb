"""Procedural YCB-like object meshes, one builder per class.

Every object is a pure function of (class name, instance, seed): shape parameters are drawn from
`np.random.default_rng([seed, instance, crc32(class name)])` within ranges that give YCB-like sizes
(largest dimension about 4-25 cm at scale 1). Meshes are built in a build frame (metres, z up,
standing objects on z = 0) with vertices about `MESH_SPACING_FACTOR * point_spacing` apart
everywhere, and then moved to the canonical frame (origin at the bounding-box centre); the build
parameters, the offset to the canonical frame and the spacings are kept in `ObjectModel.params`.

The meshes come from the builders of :mod:`render.objects.shapes` (revolve, extrude, vessel
profiles, blob, exact booleans), so composite objects are single watertight solids.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import shapely
import trimesh
from shapely.geometry import LineString, Point, Polygon, box

from render.objects.grasps import procedural_grasps
from render.objects.model import ObjectModel, ObjectSpecError
from render.objects.shapes import (
    Params,
    blob,
    cylinder,
    difference,
    extrude,
    hull,
    revolve,
    torus_handle,
    union,
    vessel_profiles,
)
from render.objects.surface import sample_surface_even, to_canonical

MESH_SPACING_FACTOR = 0.7  # mesh vertex spacing / surface point spacing
_TOP_GRASPABLE = 0.12  # metres: boxes keep one horizontal side at most this, for a top grasp


def _uniform(rng: np.random.Generator, low: float, high: float) -> float:
    return float(rng.uniform(low, high))


def _can_params(rng: np.random.Generator) -> Params:
    """A can's profile: a chamfered foot around a recessed bottom, beads (V grooves) and a neck
    taper (at least one of the two), and a raised top rim around a recessed lid, all several
    millimetres, so that no two cans are equal up to per-axis scale
    (render.objects.similarity)."""
    radius = _uniform(rng, 0.028, 0.052)
    height = _uniform(rng, 0.05, 0.16)
    neck = bool(rng.random() < 0.6)
    beads = int(rng.integers(0 if neck else 1, 4))
    chamfer, top_chamfer = _uniform(rng, 0.002, 0.004), _uniform(rng, 0.0015, 0.003)
    neck_height = min(0.25 * height, _uniform(rng, 0.008, 0.018)) if neck else 0.0
    half_width = _uniform(rng, 0.003, 0.005)
    # bead centres between fractions low and high of the straight wall, 2 mm clear of its ends
    # and of each other (fewer beads where the wall is too short)
    low, high = _uniform(rng, 0.15, 0.45), _uniform(rng, 0.55, 0.85)
    z0 = chamfer + half_width + 0.002
    z1 = height - max(neck_height, top_chamfer) - half_width - 0.002
    spread = (high - low) * (z1 - z0)
    while beads > 1 and spread / (beads - 1) < 2.0 * half_width + 0.002:
        beads -= 1
    if beads == 1:
        low = high = 0.5 * (low + high)
    return {
        "radius": radius,
        "height": height,
        "foot_chamfer": chamfer,
        "rim_width": chamfer + _uniform(rng, 0.002, 0.004),
        "bottom_recess": _uniform(rng, 0.002, 0.004),
        "top_recess": _uniform(rng, 0.003, 0.006),
        "top_chamfer": top_chamfer,
        "neck_radius": radius * _uniform(rng, 0.78, 0.9) if neck else radius,
        "neck_height": neck_height,
        "bead_heights": (z0 + (z1 - z0) * np.linspace(low, high, beads)).tolist(),
        "bead_depth": _uniform(rng, 0.002, 0.004),
        "bead_half_width": half_width,
    }


def can_profile(p: Params) -> np.ndarray:
    """(M, 2) outer (r, z) profile of a can, axis to axis counter-clockwise (metres)."""
    r, h, rt = p["radius"], p["height"], p["neck_radius"]
    w, c, ct = p["rim_width"], p["foot_chamfer"], p["top_chamfer"]
    half, depth = p["bead_half_width"], p["bead_depth"]
    profile = [(0.0, p["bottom_recess"]), (r - w, p["bottom_recess"]), (r - w, 0.0)]
    profile += [(r - c, 0.0), (r, c)]
    for z in p["bead_heights"]:
        profile += [(r, z - half), (r - depth, z), (r, z + half)]
    if p["neck_height"] > 0.0:
        profile.append((r, h - p["neck_height"]))
    profile += [(rt, h - ct), (rt - ct, h), (rt - w, h), (rt - w, h - p["top_recess"])]
    profile.append((0.0, h - p["top_recess"]))
    return np.array(profile, dtype=np.float64)


def _can_mesh(p: Params, spacing: float) -> trimesh.Trimesh:
    return revolve(can_profile(p), spacing)


def _tapered_outer(
    bottom_radius: float, top_radius: float, height: float, chamfer: float
) -> np.ndarray:
    """Outer (r, z) profile of a straight tapered vessel with a chamfered foot edge."""
    return np.array(
        [(0.0, 0.0), (bottom_radius - chamfer, 0.0), (bottom_radius, chamfer), (top_radius, height)]
    )


def _cup_params(rng: np.random.Generator, spread: np.ndarray) -> Params:
    """The taper (bottom to rim radius) and the wall's bulge (outwards, or inwards if negative,
    at mid height, relative to the rim radius) follow the instance's `spread`."""
    top = _uniform(rng, 0.03, 0.05)
    return {
        "rim_radius": top,
        "bottom_radius": top * (0.6 + 0.3 * spread[0]),
        "bulge": -0.06 + 0.16 * spread[1],
        "height": _uniform(rng, 0.06, 0.12),
        "wall_thickness": _uniform(rng, 0.003, 0.005),
        "bottom_thickness": _uniform(rng, 0.005, 0.009),
    }


def cup_outer(p: Params) -> np.ndarray:
    """Outer (r, z) profile of a cup (metres): chamfered foot, then the tapered wall bowed by
    `bulge` times the rim radius times sin(pi u), u the fraction of the height."""
    straight = _tapered_outer(p["bottom_radius"], p["rim_radius"], p["height"], chamfer=0.002)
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
    big = _uniform(rng, 0.06, 0.11)
    foot = bool(rng.random() < 0.5)
    return {
        "rim_radius": big,
        "height": _uniform(rng, 0.04, min(0.075, 0.7 * big)),
        "base_radius": big * (0.3 + 0.3 * spread[0]),
        "profile_exponent": 1.5 + 1.5 * spread[1],
        "wall_thickness": _uniform(rng, 0.003, 0.006),
        "bottom_thickness": _uniform(rng, 0.005, 0.008),
        "foot_height": _uniform(rng, 0.004, 0.008) if foot else 0.0,
        "foot_width": _uniform(rng, 0.003, 0.006) if foot else 0.0,
    }


def _bowl_mesh(p: Params, spacing: float) -> trimesh.Trimesh:
    wall, _ = vessel_profiles(_bowl_outer(p), p["wall_thickness"], p["bottom_thickness"])
    return revolve(wall, spacing)


def _bottle_params(rng: np.random.Generator) -> Params:
    height = _uniform(rng, 0.15, 0.25)
    neck = _uniform(rng, 0.011, 0.016)
    cap_height = _uniform(rng, 0.015, 0.025)
    neck_height = _uniform(rng, 0.01, 0.04)
    shoulder = height * _uniform(rng, 0.1, 0.25)
    return {
        "height": height,
        "body_radius": _uniform(rng, 0.025, 0.045),
        "neck_radius": neck,
        "cap_radius": neck + _uniform(rng, 0.001, 0.003),
        "cap_height": cap_height,
        "neck_height": neck_height,
        "shoulder_height": shoulder,
        "body_height": height - shoulder - neck_height - cap_height,
    }


def _bottle_mesh(p: Params, spacing: float) -> trimesh.Trimesh:
    rb, rn, rc, hb = p["body_radius"], p["neck_radius"], p["cap_radius"], p["body_height"]
    neck_top = hb + p["shoulder_height"] + p["neck_height"]
    u = np.linspace(0.0, 1.0, 32)[1:]
    shoulder = np.column_stack(
        [rn + (rb - rn) * 0.5 * (1.0 + np.cos(np.pi * u)), hb + p["shoulder_height"] * u]
    )
    top, bevel, chamfer = p["height"], 0.001, 0.003
    profile = np.vstack(
        [
            [(0.0, 0.0), (rb - chamfer, 0.0), (rb, chamfer), (rb, hb)],
            shoulder,
            [(rn, neck_top), (rc, neck_top), (rc, top - bevel), (rc - bevel, top), (0.0, top)],
        ]
    )
    return revolve(profile, spacing)


def _jar_params(rng: np.random.Generator) -> Params:
    radius = _uniform(rng, 0.03, 0.055)
    return {
        "radius": radius,
        "body_height": _uniform(rng, 0.05, 0.12),
        "neck_inset": _uniform(rng, 0.002, 0.006),
        "neck_height": _uniform(rng, 0.004, 0.01),
        "lid_radius": radius + _uniform(rng, 0.001, 0.004),
        "lid_height": _uniform(rng, 0.012, 0.025),
    }


def _jar_mesh(p: Params, spacing: float) -> trimesh.Trimesh:
    r, hb, n, rl = p["radius"], p["body_height"], p["neck_inset"], p["lid_radius"]
    lid_bottom = hb + p["neck_height"]
    top, c = lid_bottom + p["lid_height"], 0.003
    profile = [
        (0.0, 0.0), (r - c, 0.0), (r, c), (r, hb - n), (r - n, hb), (r - n, lid_bottom),
        (rl, lid_bottom), (rl, top - 0.002), (rl - 0.002, top), (0.0, top),
    ]  # fmt: skip
    return revolve(np.array(profile), spacing)


def _tape_params(rng: np.random.Generator, spread: np.ndarray) -> Params:
    """A roll of tape on a cardboard core; the ratio of the tape's inner to outer radius and the
    core's protrusion on each side (relative to the width) follow the instance's `spread`."""
    outer = _uniform(rng, 0.04, 0.07)
    core = _uniform(rng, 0.0015, 0.003)
    tape_inner = outer * (0.4 + 0.45 * spread[0])
    width = _uniform(rng, 0.012, 0.05)
    protrusion = 0.12 * width * spread[1]
    protrusion = protrusion if protrusion >= 0.0005 else 0.0  # below that: flush
    return {
        "inner_radius": tape_inner - core,  # the core's, the hole
        "tape_inner_radius": tape_inner,
        "outer_radius": outer,
        "width": width,
        "core_protrusion": protrusion,
        "rim_radius": outer,  # the roll's ring plays the rim for top pinch grasps
        "wall_thickness": outer - tape_inner,
        "rim_height": width + protrusion,  # the tape's top (the core stands higher)
    }


def tape_profile(p: Params) -> np.ndarray:
    """(M, 2) closed (r, z) section of a tape roll, counter-clockwise: core and tape (metres)."""
    rc, ri, ro, w, e = (
        p["inner_radius"],
        p["tape_inner_radius"],
        p["outer_radius"],
        p["width"],
        p["core_protrusion"],
    )
    if e == 0.0:
        return np.array([(rc, 0.0), (ro, 0.0), (ro, w), (rc, w)])
    return np.array(
        [(rc, 0.0), (ri, 0.0), (ri, e), (ro, e), (ro, e + w), (ri, e + w), (ri, w + 2 * e),
         (rc, w + 2 * e)]
    )  # fmt: skip


def _tape_mesh(p: Params, spacing: float) -> trimesh.Trimesh:
    return revolve(tape_profile(p), spacing, closed=True)


def _fruit_params(rng: np.random.Generator, spread: np.ndarray) -> Params:
    """An ellipsoid with bumps, made egg- or pear-like (`taper`) and pointed or flattened at the
    poles (`pointedness`) along z, both following the instance's `spread`."""
    a = _uniform(rng, 0.022, 0.045)
    count = 4
    axes = rng.normal(size=(count, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    weights = rng.dirichlet(np.ones(count))
    return {
        "semi_axes": [a, a * _uniform(rng, 0.85, 1.1), min(0.05, a * _uniform(rng, 0.8, 1.3))],
        "taper": -0.2 + 0.4 * spread[0],
        "pointedness": -0.1 + 0.22 * spread[1],
        "bump_amplitudes": (weights * _uniform(rng, 0.02, 0.06)).tolist(),
        "bump_frequencies": rng.uniform(1.5, 3.5, count).tolist(),
        "bump_phases": rng.uniform(0.0, 2.0 * np.pi, count).tolist(),
        "bump_axes": axes.tolist(),
    }


def _box_params(rng: np.random.Generator) -> Params:
    """A box: a rectangular base with chamfered or rounded vertical edges, an optional taper to
    the top and an optional overhanging lid, all of varied relative size, so no two boxes are
    equal up to per-axis scale (render.objects.similarity). `size_*` are the bounding box."""
    small = _uniform(rng, 0.025, 0.08)
    middle = _uniform(rng, max(small, 0.05), 0.16)
    large = _uniform(rng, max(middle, 0.08), 0.22)
    dims = np.array([small, middle, large])[rng.permutation(3)]
    lid = bool(rng.random() < 0.5)
    overhang = _uniform(rng, 0.004, 0.008) if lid else 0.0
    if min(dims[0], dims[1]) + 2.0 * overhang > _TOP_GRASPABLE:  # too wide from above: stand up
        lower = int(np.argmin(dims[:2]))
        dims[lower], dims[2] = dims[2], dims[lower]
    taper = _uniform(rng, 0.7, 0.9) if rng.random() < 0.5 else 1.0
    base_x, base_y, height = (float(d) for d in dims)
    return {
        "size_x": max(base_x, taper * base_x + 2.0 * overhang),
        "size_y": max(base_y, taper * base_y + 2.0 * overhang),
        "size_z": height,
        "base_x": base_x,
        "base_y": base_y,
        "corner": _uniform(rng, 0.15, 0.4) * min(base_x, base_y) * taper,
        "rounded": bool(rng.random() < 0.5),
        "taper": taper,
        "lid_overhang": overhang,
        "lid_height": height * _uniform(rng, 0.12, 0.3) if lid else 0.0,
    }


def box_outline(size_x: float, size_y: float, corner: float, rounded: bool) -> Polygon:
    """A centred size_x x size_y rectangle (metres) with its corners cut `corner` deep: chamfered
    (45 degrees) or rounded (radius `corner`)."""
    if rounded:
        inner = box(
            -size_x / 2 + corner, -size_y / 2 + corner, size_x / 2 - corner, size_y / 2 - corner
        )
        return inner.buffer(corner, quad_segs=6)
    x, y = size_x / 2.0, size_y / 2.0
    return Polygon(
        [(x - corner, -y), (x, corner - y), (x, y - corner), (x - corner, y),
         (corner - x, y), (-x, y - corner), (-x, corner - y), (corner - x, -y)]
    )  # fmt: skip


def _box_mesh(p: Params, spacing: float) -> trimesh.Trimesh:
    bx, by, t, corner, rounded = p["base_x"], p["base_y"], p["taper"], p["corner"], p["rounded"]
    body_top = p["size_z"] - p["lid_height"]
    body = extrude(box_outline(bx, by, corner / t, rounded), body_top, spacing)
    shrink = 1.0 - (1.0 - t) * body.vertices[:, 2] / body_top  # linear taper to t at the top
    body = trimesh.Trimesh(
        body.vertices * np.column_stack([shrink, shrink, np.ones_like(shrink)]), body.faces
    )
    if p["lid_height"] == 0.0:
        return body
    grow = p["lid_overhang"]
    outline = box_outline(t * bx + 2.0 * grow, t * by + 2.0 * grow, corner + grow, rounded)
    lid = extrude(outline, p["lid_height"], spacing)
    lid.apply_translation([0.0, 0.0, body_top])  # on the body's top face: an exact union
    return union([body, lid])


def _clamp_params(rng: np.random.Generator) -> Params:
    length = _uniform(rng, 0.10, 0.20)
    jaw = length * _uniform(rng, 0.3, 0.4)
    thickness = _uniform(rng, 0.012, 0.022)
    return {
        "length": length,
        "jaw_length": jaw,
        "handle_length": length - jaw,
        "arm_width": _uniform(rng, 0.012, 0.018),
        "grip_width": _uniform(rng, 0.018, 0.026),
        "handle_spread": _uniform(rng, 0.02, 0.04),
        "jaw_offset": _uniform(rng, 0.002, 0.006),
        "jaw_pad_radius": _uniform(rng, 0.008, 0.012),
        "thickness": thickness,
        "pivot_radius": _uniform(rng, 0.009, 0.014),
        "pivot_height": thickness + _uniform(rng, 0.006, 0.012),
    }


def clamp_outline(p: Params) -> Polygon:
    """The clamp's 2D outline in the xy plane (metres): two crossing arms, pivot at the origin,
    jaws towards -x, handles (with wider grips) towards +x, concave corners rounded."""
    jaw, handle, spread, offset = (
        p["jaw_length"],
        p["handle_length"],
        p["handle_spread"],
        p["jaw_offset"],
    )
    parts = []
    for side in (1.0, -1.0):
        arm = LineString(
            [
                (-jaw, -side * offset),
                (0.0, 0.0),
                (0.35 * handle, 0.5 * side * spread),
                (handle, side * spread),
            ]
        )
        grip = LineString([(0.35 * handle, 0.5 * side * spread), (handle, side * spread)])
        parts += [arm.buffer(p["arm_width"] / 2.0), grip.buffer(p["grip_width"] / 2.0)]
    parts.append(Point(-jaw, 0.0).buffer(p["jaw_pad_radius"]))
    outline = shapely.union_all(parts)
    rounding = 0.5 * min(p["arm_width"], 0.01)
    outline = outline.buffer(rounding).buffer(-rounding)
    if not isinstance(outline, Polygon):
        raise RuntimeError("the clamp outline is not a single polygon")
    return Polygon(outline.exterior)


def _clamp_mesh(p: Params, spacing: float) -> trimesh.Trimesh:
    arms = extrude(clamp_outline(p), p["thickness"], spacing)
    lift = 0.5 * (p["pivot_height"] - p["thickness"])
    pivot = cylinder(p["pivot_radius"], -lift, p["thickness"] + lift, spacing)
    return union([arms, pivot])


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
    thick = _uniform(rng, *half_thickness)
    center_z = height * _uniform(rng, *center_fraction)
    upper = min(major[1], height - center_z - thick - 0.008, center_z - thick - floor - 0.005)
    radius = _uniform(rng, min(major[0], upper), upper)
    clearance = _uniform(rng, *gap)
    return {
        "handle_center_x": wall_x(center_z) + clearance - radius + thick,
        "handle_center_z": center_z,
        "handle_major_radius": radius,
        "handle_half_thickness": thick,
        "handle_half_width": _uniform(rng, *half_width),
        "handle_gap": clearance,
    }


def _mug_params(rng: np.random.Generator) -> Params:
    top = _uniform(rng, 0.036, 0.046)
    bottom = top * _uniform(rng, 0.88, 1.0)
    height = _uniform(rng, 0.08, 0.11)
    params = {
        "rim_radius": top,
        "bottom_radius": bottom,
        "height": height,
        "wall_thickness": _uniform(rng, 0.003, 0.005),
        "bottom_thickness": _uniform(rng, 0.006, 0.009),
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
    outer = _tapered_outer(p["bottom_radius"], p["rim_radius"], p["height"], chamfer=0.002)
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
    bottom = _uniform(rng, 0.05, 0.066)
    height = _uniform(rng, 0.16, 0.23)
    params: Params = {
        "bottom_radius": bottom,
        "rim_radius": bottom * _uniform(rng, 0.75, 0.95),
        "bulge": _uniform(rng, 0.0, 0.01),
        "height": height,
        "wall_thickness": _uniform(rng, 0.003, 0.005),
        "bottom_thickness": _uniform(rng, 0.006, 0.009),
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
            "spout_length": _uniform(rng, 0.015, 0.03) if spout else 0.0,
            "spout_width": _uniform(rng, 0.03, 0.05) if spout else 0.0,
            "spout_depth": _uniform(rng, 0.02, 0.03) if spout else 0.0,
            "spout_rise": _uniform(rng, 0.005, 0.012) if spout else 0.0,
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


def _unspread(
    draw: Callable[[np.random.Generator], Params],
) -> Callable[[np.random.Generator, np.ndarray], Params]:
    """A parameter draw that does not use the instance's spread point."""
    return lambda rng, _spread: draw(rng)


@dataclass(frozen=True)
class _ClassBuilder:
    draw: Callable[[np.random.Generator, np.ndarray], Params]  # (rng, instance_spread) -> params
    build: Callable[[Params, float], trimesh.Trimesh]
    symmetry: str


_CLASSES: dict[str, _ClassBuilder] = {
    "bottle": _ClassBuilder(_unspread(_bottle_params), _bottle_mesh, "cylindrical"),
    "bowl": _ClassBuilder(_bowl_params, _bowl_mesh, "cylindrical"),
    "box": _ClassBuilder(_unspread(_box_params), _box_mesh, "none"),
    "can": _ClassBuilder(_unspread(_can_params), _can_mesh, "cylindrical"),
    "clamp": _ClassBuilder(_unspread(_clamp_params), _clamp_mesh, "none"),
    "cup": _ClassBuilder(_cup_params, _cup_mesh, "cylindrical"),
    "fruit": _ClassBuilder(_fruit_params, blob, "none"),
    "jar": _ClassBuilder(_unspread(_jar_params), _jar_mesh, "cylindrical"),
    "mug": _ClassBuilder(_unspread(_mug_params), _mug_mesh, "none"),
    "pitcher": _ClassBuilder(_unspread(_pitcher_params), _pitcher_mesh, "none"),
    "tape": _ClassBuilder(_tape_params, _tape_mesh, "cylindrical"),
}


def procedural_classes() -> tuple[str, ...]:
    """All procedural class names, sorted."""
    return tuple(sorted(_CLASSES))


def object_key(class_name: str, instance: int, seed: int) -> list[int]:
    """[seed, instance, crc32(class name)]: the seed sequence of everything random about an
    object (shape parameters; with a suffix 1 its surface samples, 2 its grasp fitting)."""
    return [seed, instance, zlib.crc32(class_name.encode("utf-8"))]


_PLASTIC = 1.324717957244746  # x^3 = x + 1: the R2 sequence's generator


def instance_spread(class_name: str, instance: int, seed: int) -> np.ndarray:
    """(2,) point in [0, 1)^2 of instance `instance` in its class's R2 low-discrepancy sequence
    (Roberts 2018), shifted by the (seed, class): the first ten instances lie at least 0.24
    apart (torus distance 0.24 or more), so the shape parameters that follow it set the
    instances of a class apart (render.objects.similarity)."""
    shift = np.random.default_rng([seed, zlib.crc32(class_name.encode("utf-8")), 3]).random(2)
    step = np.array([1.0 / _PLASTIC, 1.0 / _PLASTIC**2])
    return (shift + instance * step) % 1.0


def class_rng(class_name: str, instance: int, seed: int) -> np.random.Generator:
    """The generator of an object's shape parameters: depends only on (class, instance, seed)."""
    return np.random.default_rng(object_key(class_name, instance, seed))


def make_procedural(
    class_name: str, instance: int, seed: int, point_spacing: float = 0.005
) -> ObjectModel:
    """Build instance `instance` of a procedural class: a pure function of its arguments.

    Args:
        class_name: one of `procedural_classes()`.
        instance: non-negative instance number (different instances differ in shape).
        seed: non-negative seed of the library.
        point_spacing: target spacing of surface points, metres; mesh vertices are
            `MESH_SPACING_FACTOR` times that apart (no edge longer than 2 * point_spacing).

    Returns:
        the object in its canonical frame, with id '<class>-<instance:03d>'.

    Raises:
        ObjectSpecError: unknown class (the message lists the valid ones).
        ValueError: negative instance or seed, non-positive spacing.
    """
    if class_name not in _CLASSES:
        raise ObjectSpecError(
            f"unknown object class {class_name!r}; valid classes: {', '.join(procedural_classes())}"
        )
    if int(instance) != instance or instance < 0 or int(seed) != seed or seed < 0:
        raise ValueError(f"instance and seed must be non-negative integers, got {instance}, {seed}")
    if not point_spacing > 0.0:
        raise ValueError(f"point_spacing must be positive, got {point_spacing}")
    instance, seed = int(instance), int(seed)
    builder = _CLASSES[class_name]
    params = builder.draw(
        class_rng(class_name, instance, seed), instance_spread(class_name, instance, seed)
    )
    mesh_spacing = MESH_SPACING_FACTOR * point_spacing
    built = builder.build(params, mesh_spacing)
    mesh, offset = to_canonical(built, max_edge=2.0 * point_spacing)
    if not (mesh.is_watertight and mesh.volume > 0.0):
        raise RuntimeError(
            f"procedural {class_name} {instance} (seed {seed}) is not a closed solid"
        )
    params.update(
        {
            "canonical_offset": offset.tolist(),
            "point_spacing": float(point_spacing),
            "mesh_spacing": float(mesh_spacing),
        }
    )
    key = object_key(class_name, instance, seed)
    points, normals = sample_surface_even(mesh, point_spacing, seed=[*key, 1])
    return ObjectModel(
        object_id=f"{class_name}-{instance:03d}",
        class_name=class_name,
        mesh=mesh,
        symmetry=builder.symmetry,
        grasps=procedural_grasps(class_name, mesh, params, seed=[*key, 2]),
        surface_points=points,
        surface_normals=normals,
        source=f"procedural:{class_name}:{instance}:{seed}",
        params=params,
    )
