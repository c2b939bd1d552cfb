"""The simulated HSR-like robot at its table: model, camera, settling, IK and grasp trials.

Every trial here is decided by physics: the object is only ever moved by contacts.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from render.objects import make_procedural
from robot import hsr as hsr_module
from robot.execution import check_grasp, execute_grasp, fingers_touching, hand_collides
from robot.hsr import HEAD_CAMERA_K, HSR, HSR_XML, MAX_OPENING, WHOLE_BODY_JOINTS
from robot.ik import WholeBodyIK
from robot.scene import SCENE_XML, Scene, SceneConfig, apply_config
from robot.segmentation import segment_object
from robot.trial import observe

# docs/design.md section 6: the real robot's joints and ranges.
REAL_RANGES = {
    "torso_lift_joint": (0.0, 0.345),
    "arm_lift_joint": (0.0, 0.69),
    "arm_flex_joint": (-2.62, 0.0),
    "arm_roll_joint": (-1.92, 3.67),
    "wrist_flex_joint": (-1.75, 1.22),
    "wrist_roll_joint": (-1.92, 3.67),
}
SLIDES = {"odom_x", "odom_y", "torso_lift_joint", "arm_lift_joint"}
HINGES = {
    "odom_t",
    "arm_flex_joint",
    "arm_roll_joint",
    "wrist_flex_joint",
    "wrist_roll_joint",
    "head_pan_joint",
    "head_tilt_joint",
}


@pytest.fixture(scope="module")
def can():
    return make_procedural("can", 0, seed=0)


@pytest.fixture(scope="module")
def shared_scene(can):
    scene = Scene(can, seed=0)
    yield scene
    scene.close()


@pytest.fixture
def scene(shared_scene):
    """The can scene, reset (robot home, can settled) before each test."""
    shared_scene.reset(0)
    return shared_scene


def _top_grasp(scene, can) -> tuple[np.ndarray, float]:
    grasp = next(g for g in can.grasps if g.kind == "top")
    return scene.rest_pose @ grasp.T_obj_grasp, grasp.width


def _rotation_angle(R: np.ndarray) -> float:
    return math.acos(float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


def test_joints_are_named_and_limited_as_the_real_robot(scene):
    m = scene.model
    types = {mujoco.mjtJoint.mjJNT_SLIDE: SLIDES, mujoco.mjtJoint.mjJNT_HINGE: HINGES}
    for kind, names in types.items():
        for name in names:
            j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
            assert j >= 0, name
            assert m.jnt_type[j] == kind, name
    for name, (low, high) in REAL_RANGES.items():
        j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)
        assert m.jnt_limited[j]
        np.testing.assert_allclose(m.jnt_range[j], (low, high), err_msg=name)
    for name in ("odom_x", "odom_y", "odom_t"):
        assert not m.jnt_limited[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)]
    fingers = [
        m.jnt_range[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"hand_{s}_proximal_joint")]
        for s in "lr"
    ]
    assert sum(r[1] for r in fingers) == pytest.approx(MAX_OPENING)
    assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "head_rgbd_sensor") >= 0
    assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "grasp_site") >= 0


def _compile(path) -> mujoco.MjModel:
    return mujoco.MjSpec.from_file(str(path)).compile()


def _assert_same_model(a: mujoco.MjModel, b: mujoco.MjModel, atol: float) -> None:
    """Every array of two models equal (floats to ``atol``), and the option struct."""
    for name in dir(a):
        value = getattr(a, name, None)
        if name.startswith("_") or not isinstance(value, np.ndarray):
            continue
        other = getattr(b, name)
        assert value.shape == other.shape, name
        if value.dtype.kind == "f":
            np.testing.assert_allclose(value, other, rtol=0, atol=atol, err_msg=name)
        else:
            np.testing.assert_array_equal(value, other, err_msg=name)
    for name in ("timestep", "impratio", "noslip_iterations", "integrator", "cone"):
        assert getattr(a.opt, name) == getattr(b.opt, name), name


def test_the_robot_xml_is_a_model_on_its_own():
    m = _compile(HSR_XML)
    hsr = HSR(m)  # every name the robot's code uses resolves
    assert m.nbody == 13 and m.njnt == 13 and m.nu == 11 and m.ncam == 1
    assert m.ntendon == 1 and m.neq == 2 and m.nsite == 1
    assert hsr.actuator_id["hand_motor_joint"] == m.nu - 1
    d = mujoco.MjData(m)
    d.qpos[:] = hsr.home_qpos(m.qpos0)
    d.ctrl[:] = hsr.home_ctrl()
    mujoco.mj_step(m, d, 200)  # the robot holds its home posture on its own (no floor here)
    np.testing.assert_allclose(
        hsr.whole_body_q(d.qpos), hsr.whole_body_q(hsr.home_qpos(m.qpos0)), atol=2e-3
    )


def test_python_constants_equal_the_xml():
    """The numbers robot/hsr.py and robot/scene.py keep in Python are the XMLs' (no drift)."""
    m = _compile(HSR_XML)
    hsr = HSR(m)
    obj = mujoco.mjtObj
    for name, limits in hsr_module.JOINT_RANGES.items():
        j = mujoco.mj_name2id(m, obj.mjOBJ_JOINT, name)
        assert m.jnt_limited[j]
        np.testing.assert_array_equal(m.jnt_range[j], limits, err_msg=name)
    for name in hsr_module.FINGER_JOINTS:
        j = mujoco.mj_name2id(m, obj.mjOBJ_JOINT, name)
        np.testing.assert_array_equal(m.jnt_range[j], (0.0, hsr_module.FINGER_TRAVEL))
    hand = hsr.actuator_id[hsr_module.HAND_ACTUATOR]
    assert hsr_module.MAX_OPENING == 2 * hsr_module.FINGER_TRAVEL == m.actuator_ctrlrange[hand, 1]
    assert m.actuator_forcerange[hand, 1] == hsr_module.GRASP_FORCE
    assert m.actuator_trnid[hand, 0] == hsr.tendon_id
    for name in hsr_module.NEUTRAL:  # the neutral posture is inside the joint ranges
        low, high = m.jnt_range[hsr.joint_id[name]]
        assert low <= hsr_module.NEUTRAL[name] <= high, name
    for g in hsr.pad_geom_ids:
        np.testing.assert_array_equal(m.geom_size[g], hsr_module.PAD_HALF)
    assert m.site_pos[hsr.site_id, 2] == hsr_module.GRASP_SITE_DEPTH
    base = mujoco.mj_name2id(m, obj.mjOBJ_GEOM, "base")
    assert m.geom_size[base, 0] == hsr_module.BASE_RADIUS
    assert np.all(m.geom_contype[hsr.robot_geom_ids] == hsr_module.ROBOT_CONTYPE)
    assert np.all(m.geom_conaffinity[hsr.robot_geom_ids] == hsr_module.ROBOT_CONAFFINITY)
    # Camera: sensor size in pixels = resolution, so the intrinsics are in pixels.
    c = hsr.camera_id
    w, h = hsr_module.HEAD_CAMERA_SIZE
    np.testing.assert_array_equal(m.cam_resolution[c], (w, h))
    np.testing.assert_array_equal(m.cam_sensorsize[c], (w, h))
    fx, fy, px, py = m.cam_intrinsic[c]
    K = np.array([[fx, 0.0, w / 2 - px], [0.0, fy, h / 2 - py], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(K, HEAD_CAMERA_K, rtol=1e-7)  # the model stores float32
    # The scene's geoms use the env bit masks.
    s = _compile(SCENE_XML)
    for name in ("floor", "table_top", "table_leg_0", "table_leg_3"):
        g = mujoco.mj_name2id(s, obj.mjOBJ_GEOM, name)
        assert (s.geom_contype[g], s.geom_conaffinity[g]) == (
            hsr_module.ENV_CONTYPE,
            hsr_module.ENV_CONAFFINITY,
        )


def test_scene_xml_is_written_at_the_default_config():
    xml = _compile(SCENE_XML)
    # The default config leaves the XML alone ...
    spec = mujoco.MjSpec.from_file(str(SCENE_XML))
    apply_config(spec, SceneConfig())
    _assert_same_model(spec.compile(), xml, atol=0.0)
    # ... because it is what the XML says: writing every field of it changes nothing but roundoff.
    spec = mujoco.MjSpec.from_file(str(SCENE_XML))
    apply_config(spec, SceneConfig(), written=None)
    _assert_same_model(spec.compile(), xml, atol=1e-12)
    # A different config lands in the model.
    config = SceneConfig(table_height=0.6, table_size=(0.5, 1.0), friction=0.7, timestep=0.001)
    spec = mujoco.MjSpec.from_file(str(SCENE_XML))
    apply_config(spec, config)
    m = spec.compile()
    top = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table_top")
    assert m.geom_pos[top, 2] + m.geom_size[top, 2] == pytest.approx(0.6)
    assert m.geom_pos[top, 0] == pytest.approx(config.table_center[0])
    np.testing.assert_allclose(m.geom_size[top, :2], (0.25, 0.5))
    assert m.geom_friction[top, 0] == 0.7 and m.opt.timestep == 0.001


def test_torso_rises_at_half_the_arm_lift(scene):
    d, hsr = scene.data, scene.hsr
    lift = d.qpos[hsr.qpos_adr["arm_lift_joint"]] + 0.15
    d.ctrl[hsr.actuator_id["arm_lift_joint"]] = lift
    scene.step(int(1.5 / scene.model.opt.timestep))
    assert d.qpos[hsr.qpos_adr["arm_lift_joint"]] == pytest.approx(lift, abs=2e-3)
    assert d.qpos[hsr.qpos_adr["torso_lift_joint"]] == pytest.approx(0.5 * lift, abs=2e-3)


def test_head_camera_intrinsics_reproduce_the_table_plane(can):
    # Object moved aside (by the config, before it is dropped) so the optical axis meets the table.
    with Scene(can, seed=0, config=SceneConfig(object_offset=(0.15, 0.25))) as scene:
        depth = scene.head_depth()
        T = scene.T_world_camera()
        K = scene.K
    assert depth.shape == (480, 640) and depth.dtype == np.float32
    np.testing.assert_array_equal(K, HEAD_CAMERA_K)
    R, c = T[:3, :3], T[:3, 3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    table_z = scene.table_top_z
    # The camera looks at the table centre: the optical axis passes through it.
    centre = scene.config.table_center
    along = R.T @ (centre - c)
    assert abs(along[0]) < 1e-6 and abs(along[1]) < 1e-6 and along[2] > 0
    assert np.linalg.norm(centre - c) == pytest.approx(scene.config.camera_distance, abs=0.01)
    # Depth at the principal point (bilinear in 1/z, exact for a plane) = distance along the axis.
    expected = (table_z - c[2]) / R[2, 2]
    x, y = K[0, 2] - 0.5, K[1, 2] - 0.5  # pixel (u, v) has its centre at (u + 0.5, v + 0.5)
    u, v = int(x), int(y)
    a, b = x - u, y - v
    inv = 1.0 / depth[v : v + 2, u : u + 2].astype(np.float64)
    interpolated = 1.0 / (
        (1 - a) * (1 - b) * inv[0, 0]
        + a * (1 - b) * inv[0, 1]
        + (1 - a) * b * inv[1, 0]
        + a * b * inv[1, 1]
    )
    assert interpolated == pytest.approx(expected, abs=5e-4)
    # Every pixel whose ray meets the table top: rendered depth = ray-plane intersection.
    us, vs = np.meshgrid(np.arange(640) + 0.5, np.arange(480) + 0.5)
    rays = np.stack([(us - K[0, 2]) / K[0, 0], (vs - K[1, 2]) / K[1, 1], np.ones_like(us)], -1)
    world = rays @ R.T
    z = (table_z - c[2]) / world[..., 2]
    hit = c + z[..., None] * world
    half = 0.5 * np.asarray(scene.config.table_size) - 0.01
    on_top = (np.abs(hit[..., 0] - centre[0]) < half[0]) & (np.abs(hit[..., 1]) < half[1])
    error = np.abs(depth[on_top] - z[on_top])
    assert on_top.sum() > 50_000
    assert np.mean(error < 1e-3) > 0.97  # the rest: the object standing on the table
    assert np.median(error) < 2e-4
    # The robot itself stays out of view: nothing nearer than the table, no hole (a return
    # nearer than the sensor's range reads 0) in the lower half, which sees floor and table.
    assert depth[depth > 0].min() > 0.6
    assert np.all(depth[240:] > 0)


def test_object_settles_and_stays_put(scene):
    assert abs(scene.object_height_above_table()) < 2e-3
    start = scene.rest_pose
    scene.step(int(1.0 / scene.model.opt.timestep))
    now = scene.object_pose()
    assert np.linalg.norm(now[:3, 3] - start[:3, 3]) < 2e-3
    assert _rotation_angle(now[:3, :3].T @ start[:3, :3]) < math.radians(1.0)


def test_ik_reaches_a_target_above_the_table_without_touching_the_simulation(scene):
    ik = WholeBodyIK(scene.model, scene.hsr)
    target = np.eye(4)
    target[:3, :3] = np.diag([1.0, -1.0, -1.0])  # hand pointing down
    target[:3, 3] = scene.config.table_center + (-0.05, 0.05, 0.25)
    before = scene.data.qpos.copy()
    result = ik.solve(target, scene.data.qpos)
    np.testing.assert_array_equal(scene.data.qpos, before)
    assert result.success and result.joint_names == WHOLE_BODY_JOINTS
    reached = ik.site_pose(result.qpos, scene.data.qpos)
    assert np.linalg.norm(reached[:3, 3] - target[:3, 3]) < 2e-3
    assert _rotation_angle(reached[:3, :3].T @ target[:3, :3]) < math.radians(1.0)
    assert np.all(result.qpos[3:] >= scene.hsr.wb_lower[3:])
    assert np.all(result.qpos[3:] <= scene.hsr.wb_upper[3:])


def test_ik_reports_an_unreachable_target_as_failure(scene):
    ik = WholeBodyIK(scene.model, scene.hsr)
    target = np.eye(4)
    target[:3, 3] = (0.0, 2.0, 0.7)  # 2 m to the robot's side
    result = ik.solve(target, scene.data.qpos)
    assert not result.success
    assert result.position_error_m > 0.3
    assert not ik.reachable(target, scene.data.qpos)


def test_hand_collides_detects_the_hand_in_the_table(scene, can):
    assert not hand_collides(scene, scene.data.qpos)
    ik = WholeBodyIK(scene.model, scene.hsr)
    into_table = np.eye(4)
    into_table[:3, :3] = np.diag([1.0, -1.0, -1.0])
    into_table[:3, 3] = scene.config.table_center + (-0.15, 0.2, -0.02)
    result = ik.solve(into_table, scene.data.qpos)
    assert result.success
    assert hand_collides(scene, scene.hsr.with_whole_body_q(scene.data.qpos, result.qpos, 0.1))


def test_a_can_gripped_from_the_top_stays_in_the_hand_through_the_lift(scene, can):
    T, width = _top_grasp(scene, can)
    before = scene.data.qpos.copy()
    assert check_grasp(scene, T, width) is None  # planning only: nothing moves
    np.testing.assert_array_equal(scene.data.qpos, before)
    outcome = execute_grasp(scene, T, width)
    assert outcome.success, outcome
    assert outcome.reason == "success"
    assert outcome.finger_gap_m > 0.004
    assert outcome.lifted_m > 0.03
    assert scene.object_height_above_table() > 0.02
    assert outcome.timings["total"] < 10.0


def test_an_empty_close_reads_as_missed(scene, can):
    T, width = _top_grasp(scene, can)
    T[1, 3] += 0.18  # beside the can, in the air above the table
    outcome = execute_grasp(scene, T, width)
    assert not outcome.success
    assert outcome.reason == "missed", outcome
    assert "neither finger on the object" in outcome.detail
    assert outcome.finger_gap_m <= 0.004
    assert abs(scene.object_height_above_table()) < 5e-3  # the can was left alone


def test_a_pinch_of_a_thin_rim_is_held_though_the_pads_end_closer_than_its_wall():
    """A cup's 3.4 mm wall pinched at the rim (its annotated rim grasp): the pads sink into the
    wall, so their gap ends below the wall's thickness, and the cup is held through the lift.
    Judging by contacts, not by the gap, keeps such grasps from reading as empty closes."""
    cup = make_procedural("cup", 0, seed=0)
    wall = cup.params["wall_thickness"]
    rim = next(g for g in cup.grasps if g.kind == "top" and g.width < 0.03)
    with Scene(cup, seed=0) as scene:
        scene.reset(0)
        outcome = execute_grasp(scene, scene.rest_pose @ rim.T_obj_grasp, rim.width)
        assert outcome.success, outcome
        assert 0.0 < outcome.finger_gap_m < wall
        assert outcome.lifted_m > 0.03
        assert fingers_touching(scene, scene.data) == (True, True)


def test_bad_grasps_become_outcomes_not_exceptions(scene):
    far = np.eye(4)
    far[:3, 3] = (3.0, 0.0, 0.5)
    assert execute_grasp(scene, far, 0.05).reason == "unreachable"
    assert check_grasp(scene, far, 0.05) == "unreachable"
    broken = np.full((4, 4), np.nan)
    outcome = execute_grasp(scene, broken, 0.05)
    assert outcome.reason == "error" and not outcome.success and "finite" in outcome.detail


def test_external_view(scene):
    rgb = scene.render_external(160, 120)
    assert rgb.shape == (120, 160, 3) and rgb.dtype == np.uint8 and rgb.std() > 10


def test_the_object_segments_through_the_sensor_model(scene):
    """The head camera's view through the structured-light model (robot/sensor.py) still gives
    the table and the can: the plane within 1 deg and 5 mm of the ideal view's (about 100k
    table pixels with 2 mm noise leave the fit far tighter), the mask overlapping the ideal
    one by 80 % (the sensor loses the can's sides where they turn away from the camera, a pixel or
    two of a ~60 px wide can, and its projector shadow lies on the table, not the can)."""
    ideal, noisy = observe(scene, None), observe(scene, 5)
    assert 0 < np.mean(noisy == 0) - np.mean(ideal == 0) < 0.2
    reference = segment_object(ideal, scene.K, rng_seed=0)
    seen = segment_object(noisy, scene.K, rng_seed=0)
    tilt = np.degrees(np.arccos(min(1.0, abs(reference.plane[:3] @ seen.plane[:3]))))
    assert tilt < 1.0 and abs(reference.plane[3] - seen.plane[3]) < 0.005
    overlap = (reference.mask & seen.mask).sum() / (reference.mask | seen.mask).sum()
    assert overlap > 0.8, overlap
