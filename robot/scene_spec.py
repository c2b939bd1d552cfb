"""The grasp-trial scene's MuJoCo model: its config, scene.xml with it applied, the object added.

The fixed part is MJCF, ``robot/xmls/scene.xml`` (options, lights, floor, table, external camera;
it includes the robot's ``hsr.xml``), written at the default ``SceneConfig``.
``build_scene_spec`` loads it, writes the config fields that differ from those defaults into it
(``apply_config``), and adds the per-trial object in code (``build_objects_spec``: several, for
clutter scenes).

World frame: z up, the floor at z = 0; the robot's home base at the origin facing +x; the table's
near edge ``SceneConfig.base_clearance`` (0.30 m) beyond the base's edge, its centre on the x axis
(docs/design.md section 6, the paper's setting).

Contacts: elliptic friction cones, ``impratio`` 10 and no-slip iterations (docs/design.md section
6, grasp pitfalls); the object's contacts have condim 6 (sliding, torsional, rolling friction).
The object collides as its convex hull if nearly convex, else as CoACD's convex parts
(``robot/collision.py``), so rims, handles and the gaps of a clamp can be grasped; the parts are
massless and hidden from renders, and the visual mesh carries the mass (``density * volume``,
capped at ``max_mass``) and inertia and never collides.

Units: metres, kilograms, seconds, radians (docs/design.md section 2).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from render.mjdepth import mujoco
from render.objects import ObjectModel
from robot.collision import collision_parts
from robot.hsr import BASE_RADIUS, ENV_CONAFFINITY, ENV_CONTYPE, HSRLayout

COLLISION_GROUP = 3  # geom group of the object's collision parts: hidden from every render


@dataclass(frozen=True)
class SceneConfig:
    """Parameters of the scene (metres, kilograms, seconds, radians). The defaults of the fields
    that shape the model (table, friction, timestep, impratio, noslip_iterations, external camera,
    offscreen_size) are the values robot/xmls/scene.xml is written with.

    Attributes:
        table_size: (depth along x, width along y) of the table top.
        table_height: height of the table top surface above the floor.
        base_clearance: distance from the robot base's edge to the table's near edge.
        object_offset: (x, y) of the object's nominal place relative to the table centre.
        object_jitter: half-width of the uniform random (x, y) offset added to it.
        density: object density, kg/m^3.
        max_mass: cap of the object mass.
        friction: sliding friction of the object and the table.
        torsional_friction: the object's torsional friction (metres; condim 6 contacts).
        rolling_friction: the object's rolling friction (metres).
        lying_probability: chance that an object of ``lying_classes`` is dropped lying on its side.
        lying_classes: classes that may lie down.
        drop_height: gap between the object's lowest point and the table when it is released.
        settle_speed: linear speed (m/s) below which the object counts as at rest ...
        settle_angular_speed: ... together with this angular speed (rad/s) ...
        settle_hold: ... for this long.
        settle_max_time: give up settling after this much simulated time.
        timestep: physics time step.
        impratio: frictional-to-normal impedance ratio (elliptic cones; against slip).
        noslip_iterations: iterations of the no-slip solver after the main solver.
        depth_range: (near, far) range of the depth sensor; depth outside reads 0 (no return).
        camera_distance: the home posture raises the torso until the head camera is this far
            from the table centre. The paper raised it to about 1 m from the objects; here the
            arm, which rises twice as fast as the torso, brings the wrist into the camera's view
            for camera distances from about 0.94 to 1.1 m, so the default stays just below.
        external_camera_pos: position of the fixed external camera (trial videos).
        external_camera_target: the point it looks at.
        offscreen_size: (width, height) of the offscreen buffer; the largest external image.
    """

    table_size: tuple[float, float] = (0.6, 0.8)
    table_height: float = 0.45
    base_clearance: float = 0.30
    object_offset: tuple[float, float] = (0.0, 0.0)
    object_jitter: float = 0.03
    density: float = 400.0
    max_mass: float = 1.0
    friction: float = 1.0
    torsional_friction: float = 0.01
    rolling_friction: float = 0.002
    lying_probability: float = 0.0
    lying_classes: tuple[str, ...] = ("can", "bottle", "box", "jar", "tape")
    drop_height: float = 0.003
    settle_speed: float = 2e-3
    settle_angular_speed: float = 2e-2
    settle_hold: float = 0.1
    settle_max_time: float = 3.0
    timestep: float = 0.002
    impratio: float = 10.0
    noslip_iterations: int = 4
    depth_range: tuple[float, float] = (0.2, 5.0)
    camera_distance: float = 0.93
    external_camera_pos: tuple[float, float, float] = (1.45, -1.85, 1.6)
    external_camera_target: tuple[float, float, float] = (0.45, 0.0, 0.6)
    offscreen_size: tuple[int, int] = (1280, 960)

    @property
    def table_center(self) -> np.ndarray:
        """(3,) centre of the table top surface in the world frame."""
        x = BASE_RADIUS + self.base_clearance + 0.5 * self.table_size[0]
        return np.array([x, 0.0, self.table_height])


#: The scene at the default ``SceneConfig`` (it includes the robot's ``hsr.xml``).
SCENE_XML = Path(__file__).parent / "xmls" / "scene.xml"
#: Table top thickness and how far the legs (half side ``TABLE_LEG_HALF``) sit in from its
#: corners, metres; scene.xml is written with these (tests/test_robot_scene.py checks it).
TABLE_TOP_THICKNESS = 0.03
TABLE_LEG_INSET = 0.04
TABLE_LEG_HALF = 0.02
_ENV_GEOMS = ("floor", "table_top", *(f"table_leg_{i}" for i in range(4)))
_LEG_CORNERS = ((1, 1), (1, -1), (-1, 1), (-1, -1))  # table_leg_i's (x, y) sides
_WRITTEN = SceneConfig()  # the config scene.xml is written at


def object_mass(obj: ObjectModel, density: float, max_mass: float) -> float:
    """Mass in kg of ``obj`` at ``density`` (kg/m^3), capped at ``max_mass``."""
    mesh = obj.mesh if obj.mesh.is_watertight else obj.mesh.convex_hull
    return float(min(density * abs(mesh.volume), max_mass))


def apply_config(
    spec: mujoco.MjSpec, config: SceneConfig, written: SceneConfig | None = _WRITTEN
) -> None:
    """Write ``config``'s model fields into a spec loaded from ``SCENE_XML``: only those that
    differ from ``written`` (the config scene.xml is written at), so the default config leaves
    the XML's values untouched; ``written=None`` writes every field."""

    def changed(*names: str) -> bool:
        return written is None or any(getattr(config, n) != getattr(written, n) for n in names)

    opt = spec.option
    if changed("timestep"):
        opt.timestep = config.timestep
    if changed("impratio"):
        opt.impratio = config.impratio
    if changed("noslip_iterations"):
        opt.noslip_iterations = config.noslip_iterations
    if changed("offscreen_size"):
        spec.visual.global_.offwidth, spec.visual.global_.offheight = config.offscreen_size
    if changed("friction"):
        for name in _ENV_GEOMS:
            geom = spec.geom(name)
            geom.friction = [config.friction, *geom.friction[1:]]
    if changed("table_size", "table_height", "base_clearance"):
        x = float(config.table_center[0])
        depth, width = config.table_size
        top = spec.geom("table_top")
        top.size = [depth / 2, width / 2, TABLE_TOP_THICKNESS / 2]
        top.pos = [x, 0.0, config.table_height - TABLE_TOP_THICKNESS / 2]
        leg_h = (config.table_height - TABLE_TOP_THICKNESS) / 2
        for i, (sx, sy) in enumerate(_LEG_CORNERS):
            leg = spec.geom(f"table_leg_{i}")
            leg.size = [TABLE_LEG_HALF, TABLE_LEG_HALF, leg_h]
            leg.pos = [
                x + sx * (depth / 2 - TABLE_LEG_INSET),
                sy * (width / 2 - TABLE_LEG_INSET),
                leg_h,
            ]
    if changed("external_camera_pos", "external_camera_target"):
        # As scene.xml: x = forward cross z_world (level), y = x cross forward; MuJoCo normalises.
        pos = np.asarray(config.external_camera_pos, float)
        forward = np.asarray(config.external_camera_target, float) - pos
        right = np.cross(forward, [0.0, 0.0, 1.0])
        camera = spec.camera("external")
        camera.pos = pos.tolist()
        camera.alt.xyaxes = [*right, *np.cross(right, forward)]


def build_scene_spec(obj: ObjectModel, config: SceneConfig) -> tuple[mujoco.MjSpec, HSRLayout]:
    """The scene's spec (scene.xml with ``config`` applied, plus the object) and the robot's
    layout. The object body ``object`` (free joint ``object_free``) has its frame at the canonical
    object frame, so its pose is ``T_world_obj``."""
    spec = mujoco.MjSpec.from_file(str(SCENE_XML))
    spec.modelname = f"hsr_table_{obj.object_id}"
    apply_config(spec, config)
    add_object(spec, obj, config, "object")
    return spec, HSRLayout()


def build_objects_spec(
    objects: Sequence[ObjectModel], config: SceneConfig
) -> tuple[mujoco.MjSpec, HSRLayout]:
    """As :func:`build_scene_spec` with several objects: bodies ``object_<k>`` (free joints
    ``object_<k>_free``), the k-th of ``objects``, each in a colour of its own."""
    spec = mujoco.MjSpec.from_file(str(SCENE_XML))
    spec.modelname = f"hsr_table_{len(objects)}_objects"
    apply_config(spec, config)
    for k, obj in enumerate(objects):
        add_object(spec, obj, config, f"object_{k}", _COLOURS[k % len(_COLOURS)])
    return spec, HSRLayout()


_COLOURS = (
    (0.2, 0.45, 0.8, 1.0),
    (0.85, 0.55, 0.15, 1.0),
    (0.3, 0.65, 0.3, 1.0),
    (0.7, 0.3, 0.6, 1.0),
    (0.8, 0.8, 0.25, 1.0),
    (0.35, 0.7, 0.75, 1.0),
)


def add_object(
    spec: mujoco.MjSpec,
    obj: ObjectModel,
    config: SceneConfig,
    name: str,
    rgba: Sequence[float] = _COLOURS[0],
) -> None:
    """Add ``obj`` to ``spec`` as body ``name`` with free joint ``<name>_free`` (frame at the
    canonical object frame), its visual mesh ``name`` and collision parts
    ``<name>_collision_<k>``; it starts 1 m above the table centre."""
    mesh = spec.add_mesh(name=f"{name}_mesh")
    mesh.uservert = np.asarray(obj.mesh.vertices, dtype=np.float64).ravel().tolist()
    mesh.userface = np.asarray(obj.mesh.faces, dtype=np.int64).ravel().tolist()
    mesh.inertia = (
        mujoco.mjtMeshInertia.mjMESH_INERTIA_EXACT
        if obj.mesh.is_watertight
        else mujoco.mjtMeshInertia.mjMESH_INERTIA_CONVEX
    )
    body = spec.worldbody.add_body(name=name, pos=[float(config.table_center[0]), 0.0, 1.0])
    body.add_freejoint(name=f"{name}_free")
    # The visual mesh carries the mass and the exact inertia; it is seen, never collided.
    visual = body.add_geom(
        name=name,
        type=mujoco.mjtGeom.mjGEOM_MESH,
        meshname=f"{name}_mesh",
        rgba=list(rgba),
    )
    visual.contype, visual.conaffinity = 0, 0
    visual.mass = object_mass(obj, config.density, config.max_mass)
    # Collision: convex parts (robot/collision.py), massless, in a group renders leave out, with
    # sliding, torsional and rolling friction (condim 6): rounded objects stop rolling as real
    # ones do.
    for k, (vertices, faces) in enumerate(collision_parts(obj.mesh)):
        part_mesh = spec.add_mesh(name=f"{name}_part_{k}")
        part_mesh.uservert = vertices.ravel().tolist()
        part_mesh.userface = faces.ravel().tolist()
        part_mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_CONVEX
        geom = body.add_geom(
            name=f"{name}_collision_{k}",
            type=mujoco.mjtGeom.mjGEOM_MESH,
            meshname=f"{name}_part_{k}",
            group=COLLISION_GROUP,
            rgba=[0.9, 0.3, 0.3, 0.5],
        )
        geom.contype, geom.conaffinity = ENV_CONTYPE, ENV_CONAFFINITY
        geom.mass = 0.0
        geom.condim = 6
        geom.friction = [config.friction, config.torsional_friction, config.rolling_friction]
