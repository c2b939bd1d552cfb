"""Contact queries of a trial: the robot with the table and floor, the hand with the objects (all
of a scene's: a clutter scene's candidates are checked against every object)."""

from __future__ import annotations

import mujoco
import numpy as np

from robot.scene import Scene


def _contacts_between(
    scene: Scene, qpos: np.ndarray, mine: np.ndarray, others: np.ndarray
) -> list[tuple[int, int]]:
    """Penetrating contacts (geom of ``mine``, geom of ``others``) at configuration ``qpos``
    (nq,), computed on fresh scratch data."""
    d = mujoco.MjData(scene.model)
    d.qpos[:] = qpos
    mujoco.mj_fwdPosition(scene.model, d)
    n = d.ncon
    if n == 0:
        return []
    geoms = np.asarray(d.contact.geom[:n])
    dist = np.asarray(d.contact.dist[:n])
    a_mine, b_mine = np.isin(geoms[:, 0], mine), np.isin(geoms[:, 1], mine)
    a_other, b_other = np.isin(geoms[:, 0], others), np.isin(geoms[:, 1], others)
    hits = ((a_mine & b_other) | (b_mine & a_other)) & (dist < 0.0)
    return [
        (int(g0), int(g1)) if a_mine[k] else (int(g1), int(g0))
        for k, (g0, g1) in enumerate(geoms)
        if hits[k]
    ]


def fingers_touching(
    scene: Scene, data: mujoco.MjData, geoms: np.ndarray | None = None
) -> tuple[bool, bool]:
    """Whether the (left, right) fingers, pad or link, touch the object (any of the geoms
    ``geoms``, default every object's ``scene.object_geoms``) in ``data``'s contacts.

    This, not the pads' gap, tells a grasp from an empty close: a mug's or bowl's wall is 3-5 mm
    thick, so a firm pinch of it leaves the pads 1-4 mm apart (they sink into it a little). A
    finger counts by any of its geoms: a mug may end squeezed between one pad and the other
    finger's link."""
    objects = scene.object_geoms if geoms is None else geoms
    geoms = np.asarray(data.contact.geom[: data.ncon])
    on_object = np.isin(geoms, objects)
    bodies = scene.model.geom_bodyid[geoms]

    def touches(pad: int) -> bool:
        finger = bodies == scene.model.geom_bodyid[pad]  # (ncon, 2): a geom of the pad's body
        return bool(((finger[:, 0] & on_object[:, 1]) | (finger[:, 1] & on_object[:, 0])).any())

    left, right = scene.hsr.pad_geom_ids
    return touches(left), touches(right)


def held_object(scene: Scene, data: mujoco.MjData) -> int | None:
    """Index (``scene.object_sets``) of the first object both fingers touch in ``data``'s
    contacts, or None: the object in the hand."""
    for index, geoms in scene.object_sets():
        if all(fingers_touching(scene, data, geoms)):
            return index
    return None


def hand_collides(scene: Scene, qpos: np.ndarray) -> bool:
    """Whether the hand's geoms (wrist roll link, palm, fingers) penetrate the table or the
    object at robot configuration ``qpos`` ((nq,) model qpos, the object where it is in it)."""
    others = np.concatenate([scene.table_geoms, scene.object_geoms])
    return bool(_contacts_between(scene, qpos, scene.hsr.hand_geom_ids, others))


def robot_contacts(scene: Scene, qpos: np.ndarray) -> list[str]:
    """Names 'robot geom/other geom' of penetrating contacts at ``qpos`` (nq,) between any robot
    geom and the table or floor, and between the hand and the object; empty when clear."""
    m = scene.model
    env = np.concatenate([scene.table_geoms, [scene.floor_geom]])
    pairs = _contacts_between(scene, qpos, scene.hsr.robot_geom_ids, env)
    pairs += _contacts_between(scene, qpos, scene.hsr.hand_geom_ids, scene.object_geoms)
    name = lambda g: mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g)  # noqa: E731
    return [f"{name(a)}/{name(b)}" for a, b in pairs]
