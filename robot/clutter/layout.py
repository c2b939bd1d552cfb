"""Clutter scene layouts, seeded: ``pile`` (dropped into a square area, settled by physics) and
``packed`` (standing upright, footprints apart).

- pile: the objects, in a random order, each at a random orientation, are dropped one after
  another over a random point of the area's inner ``PILE_DROP_SHARE``, their lowest point
  ``PILE_DROP_GAP`` above the highest point of those dropped before; each is simulated until
  everything rests. The layout holds when every object's centre ends within the area, on the
  table.
- packed: the objects, largest footprint first, stand upright (canonical z up) at random yaws
  and random centres in the area, their footprints (convex hull of the object seen from above)
  at least ``gap`` apart; then settled. The layout holds when every object stays upright
  (within ``UPRIGHT_DEG``) with its centre in the area.

A layout that does not hold is drawn again from the same random stream (``MAX_LAYOUTS`` times).
World frame: z up, metres; the area is centred on the table centre.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation
from shapely.affinity import rotate, translate
from shapely.geometry import MultiPoint, Polygon

from robot.clutter.scene import ClutterScene
from robot.scene import SettleError

KINDS = ("pile", "packed")
PILE_DROP_SHARE = 0.6  # the pile's drop points lie in this central share of the area's sides
PILE_DROP_GAP = 0.02  # metres between a dropped object's lowest point and the pile's top
PACKED_GAP = 0.01  # metres between packed footprints at least
UPRIGHT_DEG = 10.0  # a packed object's z axis stays this close to the world's up
MAX_LAYOUTS = 20  # layouts drawn before giving up
MAX_PLACEMENTS = 300  # random places tried for one packed object


def in_area(scene: ClutterScene, k: int) -> bool:
    """Object ``k``'s centre lies within the scene's area (x, y), centred on the table."""
    offset = scene.data.xpos[scene.bodies[k]][:2] - scene.config.table_center[:2]
    return bool(np.all(np.abs(offset) <= 0.5 * np.asarray(scene.area)))


def upright_deg(T_world_obj: np.ndarray) -> float:
    """Angle in degrees between an object's z axis and the world's up."""
    return math.degrees(math.acos(float(np.clip(T_world_obj[2, 2], -1.0, 1.0))))


def _pose(R: np.ndarray, xy: np.ndarray, z: float) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, (xy[0], xy[1], z)
    return T


def _top(scene: ClutterScene) -> float:
    """Height of the highest hull point of the objects in the scene (the table top if none)."""
    tops = [scene.table_top_z]
    for k in np.flatnonzero(scene.in_scene):
        T = scene.object_pose(int(k))
        tops.append(float(np.max(scene.hulls[k] @ T[2, :3]) + T[2, 3]))
    return max(tops)


def pile(scene: ClutterScene, rng: np.random.Generator) -> bool:
    """Drop every object onto the pile (module docstring); whether the layout holds."""
    scene.clear()
    centre = scene.config.table_center[:2]
    half = 0.5 * PILE_DROP_SHARE * np.asarray(scene.area)
    for k in rng.permutation(len(scene.objects)):
        R = Rotation.random(random_state=rng).as_matrix()
        xy = centre + rng.uniform(-half, half)
        z = _top(scene) + PILE_DROP_GAP - float(np.min(scene.hulls[k] @ R[2]))
        scene.place(int(k), _pose(R, xy, z))
        scene.settle()
    scene.settle()
    return all(scene.on_table(k) and in_area(scene, k) for k in range(len(scene.objects)))


def footprint(scene: ClutterScene, k: int) -> Polygon:
    """Object ``k``'s footprint standing upright: the convex hull of its hull's (x, y), metres,
    in its own frame."""
    return MultiPoint([tuple(p) for p in scene.hulls[k][:, :2]]).convex_hull


def packed(scene: ClutterScene, rng: np.random.Generator, gap: float = PACKED_GAP) -> bool:
    """Stand every object upright, footprints ``gap`` apart (module docstring); whether the
    layout holds (False also when no place is left for an object)."""
    scene.clear()
    centre = scene.config.table_center[:2]
    half = 0.5 * np.asarray(scene.area)
    shapes = [footprint(scene, k) for k in range(len(scene.objects))]
    placed: list[Polygon] = []
    for k in sorted(range(len(shapes)), key=lambda i: -shapes[i].area):
        for _ in range(MAX_PLACEMENTS):
            yaw = rng.uniform(-math.pi, math.pi)
            xy = centre + rng.uniform(-half, half)
            shape = translate(rotate(shapes[k], yaw, origin=(0, 0), use_radians=True), *xy)
            if all(shape.distance(other) >= gap for other in placed):
                break
        else:
            return False
        placed.append(shape)
        R = Rotation.from_euler("z", yaw).as_matrix()
        z = scene.table_top_z + scene.config.drop_height - float(scene.hulls[k][:, 2].min())
        scene.place(k, _pose(R, xy, z))
    scene.settle()
    return all(
        scene.on_table(k) and in_area(scene, k) and upright_deg(scene.object_pose(k)) < UPRIGHT_DEG
        for k in range(len(scene.objects))
    )


def lay_out(scene: ClutterScene, kind: str, seed: int) -> None:
    """Lay ``scene`` out as ``kind`` ('pile' or 'packed') for ``seed``, the robot home.

    Raises:
        ValueError: an unknown kind.
        SettleError: no layout of ``MAX_LAYOUTS`` held.
    """
    if kind not in KINDS:
        raise ValueError(f"unknown clutter scene kind {kind!r}: choose one of {', '.join(KINDS)}")
    rng = np.random.default_rng([int(seed), KINDS.index(kind), 0xC1])
    arrange = pile if kind == "pile" else packed
    for _ in range(MAX_LAYOUTS):
        if arrange(scene, rng):
            return
    names = ", ".join(o.object_id for o in scene.objects)
    raise SettleError(
        f"no {kind} layout of {names} held in {MAX_LAYOUTS} draws (seed {seed}); use fewer "
        "objects (--config.objects_per_scene) or a larger --config.area"
    )
