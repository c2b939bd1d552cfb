"""Replaying recorded grasp trials in the 3D view (``evaluate.py trials ... --view``).

A trial record (``robot/experiments/trials.py``, ``replay_fields``) holds the object's source and
the scene's ``qpos`` at rest, as last observed in each phase of the execution and at the end. The
replay rebuilds the trial's MuJoCo model (``robot.scene.build_scene_spec`` at the default
``SceneConfig``, as ``run_trials`` uses), puts it in a recorded configuration and shows every geom
a MuJoCo viewer shows by default (groups 0-2: robot, table, floor, the object's visual mesh; not
its collision parts) as a mesh at its world pose, with the chosen grasp as a gripper (green: a
success, red: a failure) at the record's ``T_world_grasp``. World frame: the scene's (z up, floor
at z = 0, metres; docs/design.md section 6).
"""

from __future__ import annotations

import threading
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

from dgcmjax.viewer import shapes
from render.objects import ObjectModel, load_mesh_file, make_procedural
from robot.scene import SceneConfig, build_scene_spec

if TYPE_CHECKING:
    import viser

#: The phases of a record's ``qpos``, in the order they happen (robot/execution's names).
MOMENTS = (
    "rest",
    "the move to the pre-grasp",
    "the approach",
    "close",
    "the lift",
    "the hold",
    "end",
)
SUCCESS_COLOUR = (40, 200, 60)
FAILURE_COLOUR = (230, 30, 30)
PLANE_HALF_SIZE = 5.0  # metres, for an infinite plane (size 0)
CAMERA_ZOOM = 0.6  # the initial view: the external camera moved this far towards its target


class ReplayError(ValueError):
    """A record the view cannot replay; the message says why and what to do."""


def replayable(records: Iterable[dict]) -> list[dict]:
    """The records that hold what a replay needs (written since records carry ``qpos``)."""
    return [r for r in records if isinstance(r.get("qpos"), dict) and r.get("object_source")]


def moments(record: dict) -> list[str]:
    """The record's recorded configurations in the order they happened."""
    known = [m for m in MOMENTS if m in record["qpos"]]
    return known + [m for m in record["qpos"] if m not in MOMENTS]


def object_from_source(source: str, class_name: str) -> ObjectModel:
    """The object of a record: ``procedural:<class>:<instance>:<seed>`` or a mesh file's path."""
    if source.startswith("procedural:"):
        try:
            _, name, instance, seed = source.split(":")
            return make_procedural(name, int(instance), int(seed))
        except ValueError as error:
            raise ReplayError(f"object source {source!r} cannot be rebuilt: {error}") from None
    try:
        return load_mesh_file(source, class_name)
    except Exception as error:  # a moved or unreadable file: say so, not a traceback
        raise ReplayError(f"object mesh {source} cannot be loaded: {error}") from None


@dataclass(frozen=True)
class GeomMesh:
    """A visible geom as a mesh in its own frame: ``vertices`` (V, 3) metres, ``faces`` (F, 3),
    ``rgba`` (4,) in [0, 1]."""

    geom_id: int
    name: str
    vertices: np.ndarray
    faces: np.ndarray
    rgba: np.ndarray


def geom_mesh(model: mujoco.MjModel, g: int) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) of geom ``g`` in the geom's frame (MuJoCo's size conventions)."""
    kind, size = model.geom_type[g], model.geom_size[g]
    G = mujoco.mjtGeom
    if kind == G.mjGEOM_BOX:
        return shapes.box_mesh(size)
    if kind == G.mjGEOM_PLANE:
        half = [s if s > 0 else PLANE_HALF_SIZE for s in size[:2]]
        return shapes.box_mesh((half[0], half[1], 0.001), (0.0, 0.0, -0.001))
    if kind == G.mjGEOM_CYLINDER:
        return shapes.cylinder_mesh(size[0], size[1])
    if kind == G.mjGEOM_CAPSULE:
        return shapes.sphere_mesh(np.full(3, size[0]), half_length=size[1])
    if kind == G.mjGEOM_SPHERE:
        return shapes.sphere_mesh(np.full(3, size[0]))
    if kind == G.mjGEOM_ELLIPSOID:
        return shapes.sphere_mesh(size)
    if kind == G.mjGEOM_MESH:
        m = model.geom_dataid[g]
        v0, nv = model.mesh_vertadr[m], model.mesh_vertnum[m]
        f0, nf = model.mesh_faceadr[m], model.mesh_facenum[m]
        return (
            np.asarray(model.mesh_vert[v0 : v0 + nv], np.float64),
            np.asarray(model.mesh_face[f0 : f0 + nf], np.int64),
        )
    raise ReplayError(f"geom type {kind} of geom {g} is not shown")


def visible_geoms(model: mujoco.MjModel) -> list[GeomMesh]:
    """Every geom in a group MuJoCo's viewer shows by default (``MjvOption().geomgroup``), with
    its colour (its material's when it has one)."""
    shown = np.asarray(mujoco.MjvOption().geomgroup, bool)
    out = []
    for g in range(model.ngeom):
        group = int(model.geom_group[g])
        if group >= len(shown) or not shown[group]:
            continue
        mat = model.geom_matid[g]
        rgba = model.mat_rgba[mat] if mat >= 0 else model.geom_rgba[g]
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or f"geom{g}"
        vertices, faces = geom_mesh(model, g)
        out.append(GeomMesh(g, name, vertices, faces, np.asarray(rgba, np.float64)))
    return out


class ReplayModel:
    """The compiled scene of one object and scratch data to pose it."""

    def __init__(self, obj: ObjectModel, config: SceneConfig | None = None) -> None:
        spec, _ = build_scene_spec(obj, config or SceneConfig())
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self.geoms = visible_geoms(self.model)
        self.site = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "grasp_site")

    def pose(self, qpos: Sequence[float]) -> None:
        """Put the model in configuration ``qpos`` (nq,) (positions only)."""
        q = np.asarray(qpos, np.float64)
        if q.shape != (self.model.nq,):
            raise ReplayError(
                f"the record's qpos has {q.size} values, this scene {self.model.nq}: it was "
                "recorded with another robot or scene"
            )
        self.data.qpos[:] = q
        mujoco.mj_kinematics(self.model, self.data)

    def geom_pose(self, g: int) -> np.ndarray:
        """(4, 4) world pose of geom ``g`` at the last ``pose``."""
        T = np.eye(4)
        T[:3, :3] = self.data.geom_xmat[g].reshape(3, 3)
        T[:3, 3] = self.data.geom_xpos[g]
        return T

    def grasp_site_pose(self) -> np.ndarray:
        """(4, 4) world pose of ``grasp_site`` (the gripper frame) at the last ``pose``."""
        T = np.eye(4)
        T[:3, :3] = self.data.site_xmat[self.site].reshape(3, 3)
        T[:3, 3] = self.data.site_xpos[self.site]
        return T


def _outcome(record: dict) -> str:
    """'success: ...' or 'failed (reason): ...' with the first line of the record's detail."""
    detail = (record.get("detail") or "").splitlines()
    first = detail[0] if detail else ""
    return f"success: {first}" if record["success"] else f"failed ({record['reason']}): {first}"


class TrialReplay:
    """Recorded trials in a viser server: a dropdown picks the trial, another the moment."""

    def __init__(self, server: viser.ViserServer, records: Sequence[dict]) -> None:
        self.records = {r["trial_id"]: r for r in replayable(records)}
        if not self.records:
            raise ReplayError(
                "no record holds what a replay needs (records written before trials recorded "
                "their qpos): run the trials again into a new --out"
            )
        self.server = server
        self._models: dict[str, ReplayModel] = {}
        self._nodes: list[Any] = []
        self._geom_nodes: dict[int, Any] = {}
        self._lock = threading.Lock()
        config = SceneConfig()  # the view of the external camera that films trial videos
        target = np.asarray(config.external_camera_target, np.float64)
        position = np.asarray(config.external_camera_pos, np.float64)
        server.initial_camera.position = target + CAMERA_ZOOM * (position - target)
        server.initial_camera.look_at = target
        gui = server.gui
        labels = {
            f"{tid} ({'success' if r['success'] else r['reason']})": tid
            for tid, r in self.records.items()
        }
        self._trial_of = labels
        first = next(iter(self.records.values()))
        self.trial_menu = gui.add_dropdown("trial", list(labels), initial_value=next(iter(labels)))
        self.moment_menu = gui.add_dropdown(
            "moment", moments(first), initial_value=self.default_moment(first)
        )
        self.info = gui.add_markdown("")
        self.trial_menu.on_update(lambda _: self._pick(labels[self.trial_menu.value]))
        self.moment_menu.on_update(lambda _: self.move(self.moment_menu.value))
        self.show(first["trial_id"])

    def _pick(self, trial_id: str) -> None:
        """The trial dropdown's callback: a trial that cannot be shown says why in the panel."""
        try:
            self.show(trial_id)
        except ReplayError as error:
            self.info.content = f"**{trial_id}** cannot be replayed: {error}"

    @staticmethod
    def default_moment(record: dict) -> str:
        """The hand closed at the grasp when the trial got that far, else its end."""
        return "close" if "close" in record["qpos"] else "end"

    def model_for(self, record: dict) -> ReplayModel:
        source = record["object_source"]
        if source not in self._models:
            obj = object_from_source(source, record["class_name"])
            self._models[source] = ReplayModel(obj)
        return self._models[source]

    def show(self, trial_id: str, moment: str | None = None) -> None:
        """Show trial ``trial_id`` at ``moment`` (default: the hand closed at the grasp)."""
        record = self.records[trial_id]
        moment = moment or self.default_moment(record)
        with self._lock:
            replay = self.model_for(record)
            for node in self._nodes:
                node.remove()
            self._nodes, self._geom_nodes = [], {}
            replay.pose(record["qpos"][moment])
            scene = self.server.scene
            for geom in replay.geoms:
                T = replay.geom_pose(geom.geom_id)
                r, g, b, a = geom.rgba
                node = scene.add_mesh_simple(
                    f"/trial/{geom.name}",
                    geom.vertices,
                    geom.faces,
                    color=(int(255 * r), int(255 * g), int(255 * b)),
                    opacity=None if a >= 1 else float(a),
                    flat_shading=True,
                    wxyz=shapes.wxyz(T[:3, :3]),
                    position=T[:3, 3],
                )
                self._geom_nodes[geom.geom_id] = node
                self._nodes.append(node)
            if record.get("T_world_grasp") is not None:
                T = np.asarray(record["T_world_grasp"], np.float64)
                vertices, faces = shapes.gripper_mesh(float(record["width"]))
                colour = SUCCESS_COLOUR if record["success"] else FAILURE_COLOUR
                self._nodes.append(
                    scene.add_mesh_simple(
                        "/trial/chosen_grasp",
                        vertices,
                        faces,
                        color=colour,
                        opacity=0.6,
                        wxyz=shapes.wxyz(T[:3, :3]),
                        position=T[:3, 3],
                    )
                )
            self.current = (trial_id, moment)
        names = moments(record)
        self.moment_menu.options = names
        self.moment_menu.value = moment
        width = record.get("width")
        self.info.content = "\n\n".join(
            [
                f"**{trial_id}** ({record['method']}, {record['class_name']}): {_outcome(record)}",
                f"{record.get('candidates', 0)} candidates, {record.get('tried', 0)} tried"
                + (f"; opening {width * 100:.1f} cm" if width else ""),
                "Chosen grasp: green a success, red a failure.",
            ]
        )

    def move(self, moment: str) -> None:
        """Pose the shown trial's scene at another recorded ``moment``."""
        trial_id, current = self.current
        if moment == current:
            return
        record = self.records[trial_id]
        with self._lock:
            replay = self.model_for(record)
            replay.pose(record["qpos"][moment])
            for g, node in self._geom_nodes.items():
                T = replay.geom_pose(g)
                node.wxyz = shapes.wxyz(T[:3, :3])
                node.position = T[:3, 3]
            self.current = (trial_id, moment)
