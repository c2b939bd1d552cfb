"""Closed solids of revolution of the procedural library: can, bottle, jar and tape roll."""

from __future__ import annotations

import numpy as np
import trimesh

from render.objects.builder import ClassBuilder, uniform, unspread
from render.objects.shapes import Params, revolve


def _can_params(rng: np.random.Generator) -> Params:
    """A can's profile: a chamfered foot around a recessed bottom, beads (V grooves) and a neck
    taper (at least one of the two), and a raised top rim around a recessed lid, all several
    millimetres, so that no two cans are equal up to per-axis scale
    (render.objects.similarity)."""
    radius = uniform(rng, 0.028, 0.052)
    height = uniform(rng, 0.05, 0.16)
    neck = bool(rng.random() < 0.6)
    beads = int(rng.integers(0 if neck else 1, 4))
    chamfer, top_chamfer = uniform(rng, 0.002, 0.004), uniform(rng, 0.0015, 0.003)
    neck_height = min(0.25 * height, uniform(rng, 0.008, 0.018)) if neck else 0.0
    half_width = uniform(rng, 0.003, 0.005)
    # bead centres between fractions low and high of the straight wall, 2 mm clear of its ends
    # and of each other (fewer beads where the wall is too short)
    low, high = uniform(rng, 0.15, 0.45), uniform(rng, 0.55, 0.85)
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
        "rim_width": chamfer + uniform(rng, 0.002, 0.004),
        "bottom_recess": uniform(rng, 0.002, 0.004),
        "top_recess": uniform(rng, 0.003, 0.006),
        "top_chamfer": top_chamfer,
        "neck_radius": radius * uniform(rng, 0.78, 0.9) if neck else radius,
        "neck_height": neck_height,
        "bead_heights": (z0 + (z1 - z0) * np.linspace(low, high, beads)).tolist(),
        "bead_depth": uniform(rng, 0.002, 0.004),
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


def _bottle_params(rng: np.random.Generator) -> Params:
    height = uniform(rng, 0.15, 0.25)
    neck = uniform(rng, 0.011, 0.016)
    cap_height = uniform(rng, 0.015, 0.025)
    neck_height = uniform(rng, 0.01, 0.04)
    shoulder = height * uniform(rng, 0.1, 0.25)
    return {
        "height": height,
        "body_radius": uniform(rng, 0.025, 0.045),
        "neck_radius": neck,
        "cap_radius": neck + uniform(rng, 0.001, 0.003),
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
    radius = uniform(rng, 0.03, 0.055)
    return {
        "radius": radius,
        "body_height": uniform(rng, 0.05, 0.12),
        "neck_inset": uniform(rng, 0.002, 0.006),
        "neck_height": uniform(rng, 0.004, 0.01),
        "lid_radius": radius + uniform(rng, 0.001, 0.004),
        "lid_height": uniform(rng, 0.012, 0.025),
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
    outer = uniform(rng, 0.04, 0.07)
    core = uniform(rng, 0.0015, 0.003)
    tape_inner = outer * (0.4 + 0.45 * spread[0])
    width = uniform(rng, 0.012, 0.05)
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


CLASSES: dict[str, ClassBuilder] = {
    "bottle": ClassBuilder(unspread(_bottle_params), _bottle_mesh, "cylindrical"),
    "can": ClassBuilder(unspread(_can_params), _can_mesh, "cylindrical"),
    "jar": ClassBuilder(unspread(_jar_params), _jar_mesh, "cylindrical"),
    "tape": ClassBuilder(_tape_params, _tape_mesh, "cylindrical"),
}
