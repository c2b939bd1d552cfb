"""The clutter scene: the trial scene's robot and table with several objects, each in the scene
(on the table), removed or fallen (parked far away on the floor, out of every camera's view).

:class:`ClutterScene` is a :class:`robot.scene.Scene` whose object queries take an object's index
(``object_pose(k)``, ``object_height_above_table(k)``, ``object_sets()``) and default to its
``target``: the object an execution judges a push of (``aim`` picks the one nearest the grasp).
``object_geoms`` are every object's in the scene, so a grasp's hand is checked against them all
(``robot.execution``). ``reset(seed)`` lays the scene out again with the ``arrange`` it was
made with (``robot.clutter.layout.lay_out``: ``pile`` or ``packed``). Units: metres, radians, seconds; poses (4, 4) ``T_world_obj``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import mujoco
import numpy as np

from render.objects import ObjectModel
from robot.scene import Scene, SceneConfig
from robot.scene_spec import build_objects_spec

PARK_XY = (-2.5, -4.0)  # first parking place on the floor (behind the robot, out of view)
PARK_STEP = 0.5  # metres between parking places along -y


class ClutterScene(Scene):
    """Several objects on the trial scene's table.

    Attributes:
        objects: the objects, index k is body ``object_<k>``.
        kind: 'pile' or 'packed' (how ``reset`` lays them out). area: (x, y) side lengths of the
            square they are laid out in, centred on the table centre, metres.
        arrange: ``arrange(scene, kind, seed)`` lays the objects out (``reset`` calls it).
        in_scene: (n,) bool, whether object k is on the table (not removed, not fallen off).
        target: the object ``object_pose()`` and ``object_height_above_table()`` mean.
    """

    def __init__(
        self,
        objects: Sequence[ObjectModel],
        kind: str = "pile",
        area: tuple[float, float] = (0.3, 0.3),
        config: SceneConfig | None = None,
        *,
        arrange: Callable[[ClutterScene, str, int], None],
    ) -> None:
        if not objects:
            raise ValueError("a clutter scene needs at least one object")
        self.objects = list(objects)
        self.kind, self.area = kind, (float(area[0]), float(area[1]))
        self.arrange = arrange
        self.config = config or SceneConfig()
        self._compile(*build_objects_spec(self.objects, self.config))
        m = self.model
        self.bodies = [
            mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"object_{k}")
            for k in range(len(self.objects))
        ]
        self.geoms = [
            np.flatnonzero((m.geom_bodyid == b) & (m.geom_contype != 0)) for b in self.bodies
        ]
        self.visual_geoms = np.array(
            [
                mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"object_{k}")
                for k in range(len(self.objects))
            ]
        )
        joints = [
            mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"object_{k}_free")
            for k in range(len(self.objects))
        ]
        self.qpos_adr = [int(m.jnt_qposadr[j]) for j in joints]
        self.dof_adr = [int(m.jnt_dofadr[j]) for j in joints]
        self.hulls = [
            np.asarray(o.mesh.convex_hull.vertices, dtype=np.float64) for o in self.objects
        ]
        robot_qpos = np.ones(m.nq, dtype=bool)
        robot_dof = np.ones(m.nv, dtype=bool)
        for q, v in zip(self.qpos_adr, self.dof_adr, strict=True):
            robot_qpos[q : q + 7], robot_dof[v : v + 6] = False, False
        self._robot_qpos, self._robot_dof = robot_qpos, robot_dof
        self.in_scene = np.zeros(len(self.objects), dtype=bool)
        self.target = 0
        self.seed = 0
        self.clear()

    # -- state ---------------------------------------------------------------------------------
    def clear(self) -> None:
        """Physics reset: the robot home, every object parked off the table."""
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = self.home_qpos
        self.data.ctrl[:] = self.home_ctrl
        for k in range(len(self.objects)):
            self.park(k)
        mujoco.mj_forward(self.model, self.data)

    def go_home(self) -> None:
        """The robot back to its home posture at rest (the objects stay where they are), as a
        trial's reset puts it; the hand opens, so whatever it held falls."""
        self.data.qpos[self._robot_qpos] = self.home_qpos[self._robot_qpos]
        self.data.qvel[self._robot_dof] = 0.0
        self.data.ctrl[:] = self.home_ctrl
        mujoco.mj_forward(self.model, self.data)

    def place(self, k: int, T_world_obj: np.ndarray) -> None:
        """Put object ``k`` at pose (4, 4) ``T_world_obj``, at rest, in the scene."""
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(T_world_obj[:3, :3]).ravel())
        a, v = self.qpos_adr[k], self.dof_adr[k]
        self.data.qpos[a : a + 3] = T_world_obj[:3, 3]
        self.data.qpos[a + 3 : a + 7] = quat
        self.data.qvel[v : v + 6] = 0.0
        self.in_scene[k] = True

    def park(self, k: int) -> None:
        """Take object ``k`` out of the scene: at rest on the floor at its parking place."""
        T = np.eye(4)
        T[:3, 3] = (
            PARK_XY[0],
            PARK_XY[1] - PARK_STEP * k,
            0.002 - float(self.hulls[k][:, 2].min()),
        )
        self.place(k, T)
        self.in_scene[k] = False

    def settle(self, max_time: float | None = None) -> bool:
        """Step until every object in the scene rests (``config.settle_*``) for ``settle_hold``:
        True, or False after ``max_time`` (default ``config.settle_max_time``) simulated s."""
        cfg = self.config
        limit = cfg.settle_max_time if max_time is None else max_time
        still, t, chunk = 0.0, 0.0, 10
        while t < limit:
            mujoco.mj_step(self.model, self.data, chunk)
            t += chunk * cfg.timestep
            speeds = np.array(
                [self.data.qvel[v : v + 6] for k, v in enumerate(self.dof_adr) if self.in_scene[k]]
            ).reshape(-1, 6)
            if not np.all(np.isfinite(speeds)):
                return False
            linear = np.linalg.norm(speeds[:, :3], axis=1)
            angular = np.linalg.norm(speeds[:, 3:], axis=1)
            if np.all(linear < cfg.settle_speed) and np.all(angular < cfg.settle_angular_speed):
                still += chunk * cfg.timestep
                if still >= cfg.settle_hold:
                    return True
            else:
                still = 0.0
        return False

    def on_table(self, k: int) -> bool:
        """Object ``k``'s centre is above the table top's area and its lowest point no more
        than 1 cm below the top (on the table or on other objects on it)."""
        p = self.data.xpos[self.bodies[k]]
        c, half = self.config.table_center, 0.5 * np.asarray(self.config.table_size)
        inside = abs(p[0] - c[0]) < half[0] and abs(p[1] - c[1]) < half[1]
        return bool(inside and self.object_height_above_table(k) > -0.01)

    def drop_fallen(self) -> list[int]:
        """Park the objects in the scene that are no longer on the table; their indices."""
        fallen = [k for k in np.flatnonzero(self.in_scene) if not self.on_table(int(k))]
        for k in fallen:
            self.park(int(k))
        if fallen:
            mujoco.mj_forward(self.model, self.data)
        return [int(k) for k in fallen]

    def remove(self, k: int) -> None:
        """Take object ``k`` (e.g. the one just lifted) out of the scene."""
        self.park(k)
        mujoco.mj_forward(self.model, self.data)

    def aim(self, T_world_grasp: np.ndarray) -> int:
        """Make the object in the scene whose collision hull comes nearest the grasp point
        (``T_world_grasp``'s origin) the ``target``; its index. Ground truth for judging only."""
        point = np.asarray(T_world_grasp)[:3, 3]

        def distance(k: int) -> float:
            T = self.object_pose(k)
            return float(
                np.min(np.linalg.norm(self.hulls[k] @ T[:3, :3].T + T[:3, 3] - point, axis=1))
            )

        self.target = min((int(k) for k in np.flatnonzero(self.in_scene)), key=distance)
        return self.target

    # -- queries (Scene's, per object) ---------------------------------------------------------
    @property
    def object_geoms(self) -> np.ndarray:
        """Colliding geoms of every object in the scene."""
        return np.concatenate(
            [self.geoms[k] for k in np.flatnonzero(self.in_scene)] + [np.empty(0, int)]
        )

    def object_sets(self) -> list[tuple[int, np.ndarray]]:
        """(index, colliding geoms) of every object in the scene."""
        return [(int(k), self.geoms[k]) for k in np.flatnonzero(self.in_scene)]

    def object_pose(self, index: int | None = None) -> np.ndarray:
        """(4, 4) ``T_world_obj`` of object ``index`` (default ``target``) now."""
        b = self.bodies[self.target if index is None else index]
        T = np.eye(4)
        T[:3, :3] = self.data.xmat[b].reshape(3, 3)
        T[:3, 3] = self.data.xpos[b]
        return T

    def object_height_above_table(self, index: int | None = None) -> float:
        """Height in metres of object ``index``'s (default ``target``) lowest hull point above
        the table top."""
        k = self.target if index is None else index
        T = self.object_pose(k)
        return float(np.min(self.hulls[k] @ T[2, :3]) + T[2, 3] - self.table_top_z)

    def reset(self, seed: int) -> None:
        """Lay the scene out for ``seed`` (``arrange``: ``kind`` in ``area``), the robot home.

        Raises:
            SettleError: no layout of these objects came to rest as the kind requires.
        """
        self.seed = int(seed)
        self.arrange(self, self.kind, self.seed)
