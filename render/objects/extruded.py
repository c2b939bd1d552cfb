"""Extruded-outline classes of the procedural library: box (tapered, lidded) and clamp."""

from __future__ import annotations

import numpy as np
import shapely
import trimesh
from shapely.geometry import LineString, Point, Polygon, box

from render.objects.builder import ClassBuilder, uniform, unspread
from render.objects.shapes import Params, cylinder, extrude, union

_TOP_GRASPABLE = 0.12  # metres: boxes keep one horizontal side at most this, for a top grasp


def _box_params(rng: np.random.Generator) -> Params:
    """A box: a rectangular base with chamfered or rounded vertical edges, an optional taper to
    the top and an optional overhanging lid, all of varied relative size, so no two boxes are
    equal up to per-axis scale (render.objects.similarity). `size_*` are the bounding box."""
    small = uniform(rng, 0.025, 0.08)
    middle = uniform(rng, max(small, 0.05), 0.16)
    large = uniform(rng, max(middle, 0.08), 0.22)
    dims = np.array([small, middle, large])[rng.permutation(3)]
    lid = bool(rng.random() < 0.5)
    overhang = uniform(rng, 0.004, 0.008) if lid else 0.0
    if min(dims[0], dims[1]) + 2.0 * overhang > _TOP_GRASPABLE:  # too wide from above: stand up
        lower = int(np.argmin(dims[:2]))
        dims[lower], dims[2] = dims[2], dims[lower]
    taper = uniform(rng, 0.7, 0.9) if rng.random() < 0.5 else 1.0
    base_x, base_y, height = (float(d) for d in dims)
    return {
        "size_x": max(base_x, taper * base_x + 2.0 * overhang),
        "size_y": max(base_y, taper * base_y + 2.0 * overhang),
        "size_z": height,
        "base_x": base_x,
        "base_y": base_y,
        "corner": uniform(rng, 0.15, 0.4) * min(base_x, base_y) * taper,
        "rounded": bool(rng.random() < 0.5),
        "taper": taper,
        "lid_overhang": overhang,
        "lid_height": height * uniform(rng, 0.12, 0.3) if lid else 0.0,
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
    length = uniform(rng, 0.10, 0.20)
    jaw = length * uniform(rng, 0.3, 0.4)
    thickness = uniform(rng, 0.012, 0.022)
    return {
        "length": length,
        "jaw_length": jaw,
        "handle_length": length - jaw,
        "arm_width": uniform(rng, 0.012, 0.018),
        "grip_width": uniform(rng, 0.018, 0.026),
        "handle_spread": uniform(rng, 0.02, 0.04),
        "jaw_offset": uniform(rng, 0.002, 0.006),
        "jaw_pad_radius": uniform(rng, 0.008, 0.012),
        "thickness": thickness,
        "pivot_radius": uniform(rng, 0.009, 0.014),
        "pivot_height": thickness + uniform(rng, 0.006, 0.012),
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


CLASSES: dict[str, ClassBuilder] = {
    "box": ClassBuilder(unspread(_box_params), _box_mesh, "none"),
    "clamp": ClassBuilder(unspread(_clamp_params), _clamp_mesh, "none"),
}
