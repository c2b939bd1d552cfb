"""Whole-body IK (robot/ik.py): poses checked by forward kinematics on a fresh MjData, limits,
failure reporting, ranking, and that nothing but the whole-body joints of a scratch copy moves."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from render.objects import make_procedural
from robot.hsr import WHOLE_BODY_JOINTS
from robot.ik import IKConfig, WholeBodyIK
from robot.ik_bench import targets
from robot.ik_step import box_qp, right_jacobian_inverse, rotation_log
from robot.scene import Scene


@pytest.fixture(scope="module")
def scene():
    scene = Scene(make_procedural("can", 0, seed=0), seed=0)
    yield scene
    scene.close()


@pytest.fixture(scope="module")
def ik(scene):
    return WholeBodyIK(scene.model, scene.hsr)


def _cases(scene, kind: str, n: int) -> list[np.ndarray]:
    return [T for k, T in targets(scene.config.table_center, scene.table_top_z) if k == kind][:n]


def _fk_pose_error(scene, qpos: np.ndarray, q: np.ndarray, T: np.ndarray) -> tuple[float, float]:
    """Site position (m) and rotation (rad) error from ``T``, by mj_kinematics on a fresh MjData
    at ``qpos`` with the whole-body joints at ``q``."""
    data = mujoco.MjData(scene.model)
    data.qpos[:] = qpos
    data.qpos[scene.hsr.wb_qpos_adr] = q
    mujoco.mj_kinematics(scene.model, data)
    sid = scene.hsr.site_id
    R = data.site_xmat[sid].reshape(3, 3)
    cos = np.clip((np.trace(T[:3, :3].T @ R) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.linalg.norm(data.site_xpos[sid] - T[:3, 3])), math.acos(cos)


def _within_limits(scene, q: np.ndarray, q_start: np.ndarray, cfg: IKConfig) -> bool:
    hsr = scene.hsr
    arm_ok = np.all(q[3:] >= hsr.wb_lower[3:]) and np.all(q[3:] <= hsr.wb_upper[3:])
    travel = np.abs(q[:3] - q_start[:3]) <= np.asarray(cfg.base_travel) + 1e-9
    return bool(arm_ok and np.all(travel))


@pytest.mark.parametrize("kind", ["top", "side"])
def test_reached_targets_are_verified_by_forward_kinematics(scene, ik, kind):
    scene.reset(0)
    qpos = scene.data.qpos.copy()
    cfg = ik.config
    for T in _cases(scene, kind, 4):
        results = ik.solve_all(T, qpos)
        assert results[0].success and results[0].joint_names == WHOLE_BODY_JOINTS
        for r in (r for r in results if r.success):
            pos, rot = _fk_pose_error(scene, qpos, r.qpos, T)
            assert pos <= cfg.position_tolerance and rot <= cfg.rotation_tolerance
            # the reported errors are the pose's own (rotation through a quaternion: 1e-7 rad)
            assert abs(pos - r.position_error_m) < 1e-9 and abs(rot - r.rotation_error_rad) < 1e-6


def test_every_solution_keeps_joint_limits_and_base_travel(scene, ik):
    scene.reset(0)
    qpos = scene.data.qpos.copy()
    qpos[scene.hsr.wb_qpos_adr[:3]] = (0.1, -0.05, 0.3)  # travel is around the start, not 0
    q_start = scene.hsr.whole_body_q(qpos)
    far = np.eye(4)
    far[:3, 3] = (3.0, 0.0, 0.8)  # pulls the base as far as it may go
    cases = [*_cases(scene, "top", 2), *_cases(scene, "side", 2), far]
    for T in cases:
        for r in ik.solve_all(T, qpos):
            assert _within_limits(scene, np.asarray(r.qpos), q_start, ik.config)
    # the far target drives the base to (within a step of) its bound in x
    best = ik.solve(far, qpos)
    assert best.qpos[0] - q_start[0] > ik.config.base_travel[0] - 1e-3


def test_an_unreachable_target_is_a_failure_with_its_error(scene, ik):
    scene.reset(0)
    qpos = scene.data.qpos.copy()
    target = np.eye(4)
    target[:3, 3] = (0.0, 2.5, 0.7)  # 2.5 m to the robot's left: base travel 0.6 m, arm ~1 m
    results = ik.solve_all(target, qpos)
    assert not any(r.success for r in results)
    best = results[0]
    pos, rot = _fk_pose_error(scene, qpos, best.qpos, target)
    assert abs(best.position_error_m - pos) < 1e-9 and abs(best.rotation_error_rad - rot) < 1e-6
    assert best.position_error_m > 0.5
    # failures come closest first: position error plus orientation_cost metres a radian
    gaps = [r.position_error_m + ik.config.orientation_cost * r.rotation_error_rad for r in results]
    assert gaps == sorted(gaps)
    assert not ik.reachable(target, qpos)


def test_results_are_one_a_seed_successes_first_by_posture_cost(scene, ik):
    scene.reset(0)
    qpos = scene.data.qpos.copy()
    T = _cases(scene, "top", 1)[0]
    q_start = scene.hsr.whole_body_q(qpos)
    seeds = ik.seeds(q_start, T)
    results = ik.solve_all(T, qpos)
    assert len(results) == len(seeds)
    flags = [r.success for r in results]
    assert flags == sorted(flags, reverse=True)
    cfg = ik.config
    q_ref = np.concatenate([q_start[:3], cfg.reference_arm])
    w = np.asarray(cfg.posture_weights)
    costs = [float(np.sum(w * (r.qpos - q_ref) ** 2)) for r in results if r.success]
    assert len(costs) >= 2 and costs == sorted(costs)


def test_only_whole_body_joints_move_and_the_simulation_is_untouched(scene, ik):
    scene.reset(0)
    hsr = scene.hsr
    qpos = scene.data.qpos.copy()
    # other joints off home, the torso and a finger a little outside their ranges (as contacts
    # can push them): frozen, they neither move nor make the problem infeasible
    for name, value in (
        ("torso_lift_joint", -2e-3),
        ("head_pan_joint", 0.4),
        ("hand_l_proximal_joint", 0.07),
    ):
        qpos[hsr.qpos_adr[name]] = value
    scene.data.qpos[:] = qpos
    state = {k: getattr(scene.data, k).copy() for k in ("qpos", "qvel", "ctrl", "xpos")}
    time0 = scene.data.time
    T = _cases(scene, "side", 1)[0]
    result = ik.solve(T, scene.data.qpos)
    assert result.success
    for key, before in state.items():
        np.testing.assert_array_equal(getattr(scene.data, key), before, err_msg=key)
    assert scene.data.time == time0
    others = np.setdiff1d(np.arange(scene.model.nq), hsr.wb_qpos_adr)
    np.testing.assert_array_equal(ik.scratch.qpos[others], qpos[others])
    assert ik.scratch is not scene.data
    scene.reset(0)


def test_a_single_seed_solve_stays_near_its_seed(scene, ik):
    """The approach line's waypoints: seeded and referenced at the previous one, the solution is
    the nearby one (plan.py rejects jumps over 0.5)."""
    scene.reset(0)
    qpos = scene.data.qpos.copy()
    T = _cases(scene, "top", 1)[0]
    grasp = ik.solve(T, qpos)
    back = T.copy()
    back[:3, 3] -= 0.05 * T[:3, 2]
    start = scene.hsr.with_whole_body_q(qpos, grasp.qpos)
    step = ik.solve(back, start, seeds=[grasp.qpos], reference=grasp.qpos)
    assert step.success
    assert np.max(np.abs(step.qpos - grasp.qpos)) < 0.3


def test_box_qp_matches_daqp_and_stays_feasible():
    """robot.ik_step's active-set QP against daqp (a second solver) on random box QPs."""
    daqp = pytest.importorskip("daqp")
    rng = np.random.default_rng(0)
    for k in range(200):
        M = rng.normal(size=(8, 8))
        H, c = M @ M.T + 1e-3 * np.eye(8), 3.0 * rng.normal(size=8)
        lo, hi = -rng.uniform(0.0, 1.0, 8), rng.uniform(0.0, 1.0, 8)
        lo[0] = 0.0 if k % 3 == 0 else lo[0]  # a variable at its bound where it starts
        x = np.zeros(8)
        box_qp(H, c, lo, hi, x)
        ref, _, flag, _ = daqp.solve(H, c, np.zeros((0, 8)), hi, lo, np.zeros(8, np.int32))
        assert flag == 1
        np.testing.assert_allclose(x, ref, atol=1e-9)
        assert np.all(x >= lo) and np.all(x <= hi)


def test_rotation_log_and_its_jacobian_against_finite_differences():
    rng = np.random.default_rng(1)
    for k in range(100):
        axis = rng.normal(size=3)
        angle = math.pi - 1e-6 if k == 0 else rng.uniform(0.0, math.pi - 0.05)
        phi = axis / np.linalg.norm(axis) * angle
        quat = np.empty(4)
        mujoco.mju_axisAngle2Quat(quat, axis / np.linalg.norm(axis), angle)
        R = np.empty(9)
        mujoco.mju_quat2Mat(R, quat)
        R = R.reshape(3, 3)
        np.testing.assert_allclose(rotation_log(R), phi, atol=1e-8)
        if k == 0:
            continue
        d = 1e-6 * rng.normal(size=3)  # log(R exp(d)) = phi + Jr^-1(phi) d + O(d^2)
        dq, dR = np.empty(4), np.empty(9)
        mujoco.mju_axisAngle2Quat(dq, d / np.linalg.norm(d), np.linalg.norm(d))
        mujoco.mju_quat2Mat(dR, dq)
        moved = rotation_log(R @ dR.reshape(3, 3))
        np.testing.assert_allclose(moved, phi + right_jacobian_inverse(phi) @ d, atol=1e-10)


def test_solutions_minimise_the_posture_cost_on_the_target_pose(scene, ik):
    """First-order optimality of the chosen configuration, from forward kinematics on a fresh
    MjData: where no limit is near, the posture cost's gradient has no component in the null
    space of the site's 6 x 8 Jacobian (moving along it keeps the pose and lowers nothing): within
    3% of the gradient here, the redundancy settled to steps of 1e-3 (stopping at the first state
    within tolerance instead, ``polish_iterations=1``, leaves 16%)."""
    scene.reset(0)
    qpos = scene.data.qpos.copy()
    hsr, cfg = scene.hsr, ik.config
    q_start = hsr.whole_body_q(qpos)
    q_ref = np.concatenate([q_start[:3], cfg.reference_arm])
    w = np.asarray(cfg.posture_weights)
    lower, upper = hsr.wb_lower.copy(), hsr.wb_upper.copy()
    lower[:3], upper[:3] = q_start[:3] - cfg.base_travel, q_start[:3] + cfg.base_travel
    checked = 0
    for T in [*_cases(scene, "top", 6), *_cases(scene, "side", 6)]:
        q = ik.solve(T, qpos).qpos
        if np.min(np.minimum(q - lower, upper - q)) < 0.02:
            continue  # a limit in reach: the optimum is a KKT point with its multiplier
        data = mujoco.MjData(scene.model)
        data.qpos[:] = hsr.with_whole_body_q(qpos, q)
        mujoco.mj_kinematics(scene.model, data)
        mujoco.mj_comPos(scene.model, data)
        jacp, jacr = np.zeros((3, scene.model.nv)), np.zeros((3, scene.model.nv))
        mujoco.mj_jacSite(scene.model, data, jacp, jacr, hsr.site_id)
        J = np.vstack([jacp, jacr])[:, hsr.wb_dof_adr]
        null = np.linalg.svd(J)[2][6:]  # (2, 8) orthonormal basis of the null space
        gradient = 2.0 * w * (q - q_ref)
        assert np.linalg.norm(null @ gradient) < 0.03 * max(np.linalg.norm(gradient), 1e-3)
        checked += 1
    assert checked >= 6
