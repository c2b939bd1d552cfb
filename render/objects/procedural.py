"""The procedural YCB-like object library: make_procedural(class name, instance, seed).

Every object is a pure function of (class name, instance, seed): shape parameters are drawn from
`np.random.default_rng([seed, instance, crc32(class name)])` within ranges that give YCB-like sizes
(largest dimension about 4-25 cm at scale 1). Meshes are built in a build frame (metres, z up,
standing objects on z = 0) with vertices about `MESH_SPACING_FACTOR * point_spacing` apart
everywhere, and then moved to the canonical frame (origin at the bounding-box centre); the build
parameters, the offset to the canonical frame and the spacings are kept in `ObjectModel.params`.

The classes' parameter draws and mesh builders are grouped by family (`revolved`, `vessels`,
`handled`, `extruded`, `fruit`); their meshes come from the builders of
:mod:`render.objects.shapes` (revolve, extrude, vessel profiles, blob, exact booleans), so
composite objects are single watertight solids.
"""

from __future__ import annotations

import zlib

import numpy as np

from render.objects import extruded, fruit, handled, revolved, vessels
from render.objects.builder import ClassBuilder
from render.objects.extruded import box_outline, clamp_outline
from render.objects.grasps import procedural_grasps
from render.objects.model import ObjectModel, ObjectSpecError
from render.objects.revolved import can_profile, tape_profile
from render.objects.surface import sample_surface_even, to_canonical
from render.objects.vessels import cup_outer

__all__ = [
    "MESH_SPACING_FACTOR",
    "box_outline",
    "can_profile",
    "clamp_outline",
    "class_rng",
    "cup_outer",
    "instance_spread",
    "make_procedural",
    "object_key",
    "procedural_classes",
    "tape_profile",
]

MESH_SPACING_FACTOR = 0.7  # mesh vertex spacing / surface point spacing

_CLASSES: dict[str, ClassBuilder] = dict(
    sorted(
        {
            **revolved.CLASSES,
            **vessels.CLASSES,
            **handled.CLASSES,
            **extruded.CLASSES,
            **fruit.CLASSES,
        }.items()
    )
)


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
