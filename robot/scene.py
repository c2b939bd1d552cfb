"""The grasp-trial scene: floor, a 45 cm table, the HSR-like robot facing it, one object on it.

The model (``robot/scene_spec.py``: ``SceneConfig``, ``robot/xmls/scene.xml`` with the config
applied, the per-trial object) is compiled here and simulated. In the home posture the robot is
neutral with the torso raised until the head camera is ``camera_distance`` (0.93 m) from the
table centre, and the head aims at that centre (docs/design.md section 6, the paper's setting).

The object rests on the table in a physically settled pose: it is dropped from a few millimetres
above the table at a random (seeded) place and yaw, optionally lying on its side, and simulated
until it stops; nothing moves it by hand afterwards. ``Scene.reset(seed)`` does this again (robot
back home), so many trials run in one process.

The head camera renders depth through ``render.mjdepth.OffscreenRenderer`` with the Xtion's exact
pinhole intrinsics (``HEAD_CAMERA_K``, 640 x 480), ideal; ``robot/sensor.py`` models what the
structured-light sensor makes of it. Units: metres, radians, seconds; poses are (4, 4)
``T_a_b`` (docs/design.md section 2).
"""

from __future__ import annotations

import math

import numpy as np

from render.mjdepth import OffscreenRenderer, mujoco
from render.objects import ObjectModel
from robot.hsr import HEAD_CAMERA_K, HEAD_CAMERA_SIZE, HSR, HSRLayout
from robot.scene_spec import (
    COLLISION_GROUP,
    SCENE_XML,
    TABLE_LEG_HALF,
    TABLE_LEG_INSET,
    TABLE_TOP_THICKNESS,
    SceneConfig,
    apply_config,
    build_scene_spec,
    object_mass,
)

__all__ = [
    "COLLISION_GROUP",
    "SCENE_XML",
    "TABLE_LEG_HALF",
    "TABLE_LEG_INSET",
    "TABLE_TOP_THICKNESS",
    "Scene",
    "SceneConfig",
    "SettleError",
    "apply_config",
    "build_scene_spec",
    "object_mass",
]

# ------------------------------------------------------------------------------------ geometry


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rot_x(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


# ------------------------------------------------------------------------------------ scene


class SettleError(RuntimeError):
    """The object could not be brought to rest on the table."""


class Scene:
    """A compiled trial scene with its simulation state.

    Attributes:
        obj: the object on the table.
        config: the scene parameters.
        model, data: MuJoCo model and the simulation's data (physics state).
        hsr: the robot's ids (``robot.hsr.HSR``).
        K: (3, 3) intrinsics of the head camera's 640 x 480 image, pixels.
        seed: the seed of the last ``reset``.
        rest_pose: (4, 4) ``T_world_obj`` recorded when the object settled.
        visual_geoms: (n,) the objects' visual geoms (here the one), as ``instance_masks``
            numbers them.
    """

    def __init__(self, obj: ObjectModel, seed: int = 0, config: SceneConfig | None = None) -> None:
        self.obj = obj
        self.config = config or SceneConfig()
        self._compile(*build_scene_spec(obj, self.config))
        m = self.model
        self.object_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "object")
        # The object's colliding geoms (its convex parts; the visual mesh does not collide).
        self.object_geoms = np.flatnonzero(
            (m.geom_bodyid == self.object_body) & (m.geom_contype != 0)
        )
        joint = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "object_free")
        self.object_qpos_adr = int(m.jnt_qposadr[joint])
        self.visual_geoms = np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "object")])
        self.object_dof_adr = int(m.jnt_dofadr[joint])
        # Vertices of the collision hull in the object frame: the object's lowest point.
        self._hull = np.asarray(obj.mesh.convex_hull.vertices, dtype=np.float64)
        self.seed = int(seed)
        self.rest_pose = np.eye(4)
        self.reset(seed)

    def _compile(self, spec: mujoco.MjSpec, layout: HSRLayout) -> None:
        """Compile ``spec``; resolve the robot, table and cameras; find the home posture."""
        self.model = spec.compile()
        self.data = mujoco.MjData(self.model)
        self.hsr = HSR(self.model, layout)
        m = self.model
        self.table_geoms = np.array(
            [
                mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n)
                for n in ["table_top"] + [f"table_leg_{i}" for i in range(4)]
            ]
        )
        self.floor_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        self.external_camera = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "external")
        self.K = HEAD_CAMERA_K.copy()
        self.table_top_z = float(self.config.table_height)
        self._scratch = mujoco.MjData(m)  # for rendering and queries; never the physics state
        self._renderer: OffscreenRenderer | None = None
        self._segmenter: mujoco.Renderer | None = None
        self._external: dict[tuple[int, int], mujoco.Renderer] = {}
        self.home_qpos, self.home_ctrl = self._home_posture()

    # -- posture -------------------------------------------------------------------------------
    def _home_posture(self) -> tuple[np.ndarray, np.ndarray]:
        """Robot home qpos (nq,) and its controls (nu,): the neutral posture with the torso
        raised (through the arm lift it follows) until the camera is ``camera_distance`` from
        the table centre, and the head aimed at that centre (the paper's setting)."""
        hsr, target = self.hsr, self.config.table_center
        qpos = hsr.home_qpos(self.model.qpos0)
        lift_adr, torso_adr = hsr.qpos_adr["arm_lift_joint"], hsr.qpos_adr["torso_lift_joint"]

        def pose_at(lift: float) -> tuple[float, float, float]:
            qpos[lift_adr], qpos[torso_adr] = lift, 0.5 * lift
            pan, tilt = self._aim_head(qpos, target)
            qpos[hsr.qpos_adr["head_pan_joint"]] = pan
            qpos[hsr.qpos_adr["head_tilt_joint"]] = tilt
            mujoco.mj_kinematics(self.model, self._scratch)
            mujoco.mj_camlight(self.model, self._scratch)
            distance = float(np.linalg.norm(hsr.T_world_camera(self._scratch)[:3, 3] - target))
            return distance, pan, tilt

        low, high = hsr.wb_lower[3], hsr.wb_upper[3]  # arm lift range
        for _ in range(30):  # the camera's distance grows with the lift
            mid = 0.5 * (low + high)
            if pose_at(mid)[0] < self.config.camera_distance:
                low = mid
            else:
                high = mid
        lift = 0.5 * (low + high)
        _, pan, tilt = pose_at(lift)
        ctrl = hsr.home_ctrl()
        for name, value in (
            ("arm_lift_joint", lift),
            ("head_pan_joint", pan),
            ("head_tilt_joint", tilt),
        ):
            ctrl[hsr.actuator_id[name]] = value
        return qpos, ctrl

    def _aim_head(self, qpos: np.ndarray, target: np.ndarray) -> tuple[float, float]:
        """Head (pan, tilt) in radians whose optical axis passes through world point ``target``
        (Gauss-Newton on the target's normalised image coordinates, on scratch data)."""
        pan_adr = self.hsr.qpos_adr["head_pan_joint"]
        tilt_adr = self.hsr.qpos_adr["head_tilt_joint"]
        d = self._scratch
        d.qpos[:] = qpos

        def residual(angles: np.ndarray) -> np.ndarray:
            d.qpos[pan_adr], d.qpos[tilt_adr] = angles
            mujoco.mj_kinematics(self.model, d)
            mujoco.mj_camlight(self.model, d)
            T = self.hsr.T_world_camera(d)
            p = T[:3, :3].T @ (target - T[:3, 3])
            return p[:2] / p[2]

        angles = np.array([qpos[pan_adr], qpos[tilt_adr]], dtype=np.float64)
        for _ in range(20):
            r = residual(angles)
            if np.max(np.abs(r)) < 1e-9:
                break
            J = np.empty((2, 2))
            for k in range(2):
                step = np.zeros(2)
                step[k] = 1e-6
                J[:, k] = (residual(angles + step) - r) / 1e-6
            angles = angles - np.linalg.solve(J, r)
        return float(angles[0]), float(angles[1])

    # -- reset and settling --------------------------------------------------------------------
    def reset(self, seed: int) -> None:
        """Robot to its home posture, object dropped at a new random pose (from ``seed``) and
        simulated until it rests. Records ``rest_pose``.

        Raises:
            SettleError: the object did not come to rest on the table in five drops.
        """
        self.seed = int(seed)
        rng = np.random.default_rng([self.seed, 0x5EED])
        for _ in range(5):
            self._drop(rng)
            if self._settle():
                self.rest_pose = self.object_pose()
                return
        raise SettleError(
            f"{self.obj.object_id} did not come to rest on the table (seed {self.seed}); "
            "check its mesh and SceneConfig.settle_* / object_jitter"
        )

    def _drop(self, rng: np.random.Generator) -> None:
        cfg = self.config
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = self.home_qpos
        self.data.ctrl[:] = self.home_ctrl
        R = _rot_z(rng.uniform(-math.pi, math.pi))
        if self.obj.class_name in cfg.lying_classes and rng.random() < cfg.lying_probability:
            R = R @ _rot_x(math.pi / 2)
        xy = (
            self.config.table_center[:2]
            + np.asarray(cfg.object_offset)
            + rng.uniform(-cfg.object_jitter, cfg.object_jitter, 2)
        )
        z = self.table_top_z - float(np.min(self._hull @ R[2])) + cfg.drop_height
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, R.ravel())
        a = self.object_qpos_adr
        self.data.qpos[a : a + 3] = (xy[0], xy[1], z)
        self.data.qpos[a + 3 : a + 7] = quat
        mujoco.mj_forward(self.model, self.data)

    def _settle(self) -> bool:
        """Step until the object rests (True) or falls off / times out (False)."""
        cfg = self.config
        still, t = 0.0, 0.0
        chunk = 10
        while t < cfg.settle_max_time:
            mujoco.mj_step(self.model, self.data, chunk)
            t += chunk * cfg.timestep
            v = self.data.qvel[self.object_dof_adr : self.object_dof_adr + 6]
            if not np.all(np.isfinite(v)) or self.object_height_above_table() < -0.01:
                return False
            if (
                np.linalg.norm(v[:3]) < cfg.settle_speed
                and np.linalg.norm(v[3:]) < cfg.settle_angular_speed
            ):
                still += chunk * cfg.timestep
                if still >= cfg.settle_hold:
                    return self._on_table()
            else:
                still = 0.0
        return False

    def _on_table(self) -> bool:
        """The object's lowest point is on the table top and its centre above the top's area."""
        p = self.data.xpos[self.object_body]
        c = self.config.table_center
        half = 0.5 * np.asarray(self.config.table_size)
        inside = abs(p[0] - c[0]) < half[0] and abs(p[1] - c[1]) < half[1]
        return inside and abs(self.object_height_above_table()) < 0.005

    def step(self, n: int = 1) -> None:
        """Advance the physics ``n`` time steps."""
        mujoco.mj_step(self.model, self.data, n)

    # -- state queries -------------------------------------------------------------------------
    def object_sets(self) -> list[tuple[int, np.ndarray]]:
        """(index, colliding geoms) of every object in the scene: here the one, index 0
        (``robot.clutter``'s scenes hold several)."""
        return [(0, self.object_geoms)]

    def object_pose(self, index: int | None = None) -> np.ndarray:
        """(4, 4) ``T_world_obj`` of the object's canonical frame now (``index``: which object;
        a trial scene holds one, None or 0)."""
        T = np.eye(4)
        T[:3, :3] = self.data.xmat[self.object_body].reshape(3, 3)
        T[:3, 3] = self.data.xpos[self.object_body]
        return T

    def object_height_above_table(self, index: int | None = None) -> float:
        """Height in metres of the object's lowest (collision hull) point above the table top
        (``index`` as ``object_pose``)."""
        T = self.object_pose()
        return float(np.min(self._hull @ T[2, :3]) + T[2, 3] - self.table_top_z)

    def T_world_camera(self) -> np.ndarray:
        """(4, 4) pose of the head camera's OpenCV frame (x right, y down, z forward) now."""
        self._sync_scratch()
        return self.hsr.T_world_camera(self._scratch)

    def _sync_scratch(self) -> mujoco.MjData:
        """Scratch data at the simulation's current configuration, positions computed."""
        d = self._scratch
        d.qpos[:] = self.data.qpos
        d.qvel[:] = 0.0
        mujoco.mj_fwdPosition(self.model, d)
        mujoco.mj_camlight(self.model, d)
        return d

    # -- images --------------------------------------------------------------------------------
    def head_depth(self) -> np.ndarray:
        """(480, 640) float32 depth in metres along the head camera's optical axis, 0 where
        nothing is hit or outside ``config.depth_range``. Ideal: ``robot.sensor`` models the
        sensor."""
        if self._renderer is None:
            w, h = HEAD_CAMERA_SIZE
            self._renderer = OffscreenRenderer(self.model, w, h)
            self._renderer.option.geomgroup[COLLISION_GROUP] = 0
            self._renderer.set_intrinsics(self.hsr.camera_id, self.K)
        depth = self._renderer.depth(self._sync_scratch(), self.hsr.camera_id)
        near, far = self.config.depth_range
        depth[(depth < near) | (depth > far)] = 0.0
        return depth

    def instance_masks(self) -> np.ndarray:
        """(480, 640) int the simulator's instance mask of the head camera's view: object k's
        pixels (its visual geom ``visual_geoms[k]``) hold k, all others -1 (the same pinhole as
        ``head_depth``)."""
        self.head_depth()  # sets the camera's intrinsics in the model
        if self._segmenter is None:
            w, h = HEAD_CAMERA_SIZE
            self._segmenter = mujoco.Renderer(self.model, height=h, width=w)
            self._segmenter.enable_segmentation_rendering()
        option = mujoco.MjvOption()
        option.geomgroup[COLLISION_GROUP] = 0
        self._segmenter.update_scene(
            self._sync_scratch(), camera=self.hsr.camera_id, scene_option=option
        )
        ids = self._segmenter.render()
        geom = np.where(ids[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), ids[..., 0], -1)
        lookup = np.full(self.model.ngeom + 1, -1)
        lookup[self.visual_geoms] = np.arange(len(self.visual_geoms))
        return lookup[geom]

    def render_external(self, width: int = 640, height: int = 480) -> np.ndarray:
        """(height, width, 3) uint8 RGB image from the fixed external camera (robot and table)."""
        key = (int(width), int(height))
        renderer = self._external.get(key)
        if renderer is None:
            renderer = mujoco.Renderer(self.model, height=key[1], width=key[0])
            self._external[key] = renderer
        option = mujoco.MjvOption()
        option.geomgroup[COLLISION_GROUP] = 0
        renderer.update_scene(
            self._sync_scratch(), camera=self.external_camera, scene_option=option
        )
        return renderer.render().copy()

    def close(self) -> None:
        """Free the rendering contexts."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._segmenter is not None:
            self._segmenter.close()
            self._segmenter = None
        for renderer in self._external.values():
            renderer.close()
        self._external.clear()

    def __enter__(self) -> Scene:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
