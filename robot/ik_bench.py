"""Benchmark of the whole-body IK (robot/ik.py) on a fixed seeded set of grasp targets.

    python -m robot.ik_bench --json ik-bench.json [--before REF]

The targets lie above the table of the can scene, the robot at home: top-down (approach straight
down, any yaw) and side ones (approach level, pointing away from the robot within 35 degrees),
and a few out of reach (metres away, or high above). Each is one grasp solve,
``WholeBodyIK.solve_all`` with its default seeds, timed; every success is checked by forward
kinematics on a fresh ``MjData`` at the returned configuration. Prints and writes the solve time
median / p90 (milliseconds), the successes, the largest errors, the limits kept and the posture
cost (the ranking's) of each chosen solution.

``--before REF`` runs the same benchmark, in the same command, on the solver of git commit REF
(a detached worktree ``/tmp/ik-bench-<commit>``, this file run there with it first on the path)
and reports the ratio of the medians and how the chosen solutions' posture costs moved.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import mujoco
import numpy as np
from tqdm import tqdm

REPO = Path(__file__).resolve().parents[1]
N_TOP, N_SIDE = 24, 24  # reachable targets of each kind
#: Out-of-reach target positions relative to the table centre (metres): to the robot's sides,
#: far behind the table, high above it.
UNREACHABLE = ((-0.6, 2.0, 0.4), (-0.6, -2.0, 0.4), (2.5, 0.0, 0.2), (0.0, 0.0, 1.5))
#: The posture cost that ranks solutions, before and after (IKConfig.posture_weights of the mink
#: solver and after it): base x, y, yaw, arm lift, flex, roll, wrist flex, wrist roll.
POSTURE_WEIGHTS = np.array([5.0, 5.0, 1.0, 0.0, 0.1, 0.1, 0.1, 0.1])


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def targets(
    table_center: np.ndarray, table_top_z: float, seed: int = 0
) -> list[tuple[str, np.ndarray]]:
    """(kind, (4, 4) T_world_site) of the benchmark: 'top', 'side', then 'unreachable'."""
    rng = np.random.default_rng(seed)
    out: list[tuple[str, np.ndarray]] = []
    for kind, n in (("top", N_TOP), ("side", N_SIDE)):
        for _ in range(n):
            T = np.eye(4)
            if kind == "top":  # z (approach) down, x (closing) at any yaw
                T[:3, :3] = _rot_z(rng.uniform(-math.pi, math.pi)) @ np.diag([1.0, -1.0, -1.0])
                height = rng.uniform(0.05, 0.3)
            else:  # z level away from the robot, x (closing) vertical
                z = _rot_z(rng.uniform(-0.6, 0.6))[:, 0]
                x = np.array([0.0, 0.0, 1.0])
                T[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
                height = rng.uniform(0.05, 0.25)
            xy = table_center[:2] + (rng.uniform(-0.2, 0.2), rng.uniform(-0.3, 0.3))
            T[:3, 3] = (*xy, table_top_z + height)
            out.append((kind, T))
    for offset in UNREACHABLE:
        T = np.eye(4)
        T[:3, 3] = (table_center[0] + offset[0], offset[1], table_top_z + offset[2])
        out.append(("unreachable", T))
    return out


def _fk_errors(model: mujoco.MjModel, qpos: np.ndarray, T: np.ndarray) -> tuple[float, float]:
    """Position (m) and rotation (rad) error of grasp_site from ``T`` at (nq,) ``qpos``, by
    ``mj_kinematics`` on a fresh ``MjData``."""
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "grasp_site")
    R = data.site_xmat[sid].reshape(3, 3)
    cos = np.clip((np.trace(T[:3, :3].T @ R) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.linalg.norm(data.site_xpos[sid] - T[:3, 3])), math.acos(cos)


def benchmark() -> dict:
    """Solve every target once from the home posture; the report (see the module docstring)."""
    from render.objects import make_procedural
    from robot.hsr import ARM_JOINTS, NEUTRAL
    from robot.ik import WholeBodyIK
    from robot.scene import Scene

    scene = Scene(make_procedural("can", 0, seed=0), seed=0)
    model, hsr = scene.model, scene.hsr
    qpos = scene.data.qpos.copy()
    ik = WholeBodyIK(model, hsr)
    cases = targets(scene.config.table_center, scene.table_top_z)
    ik.solve_all(cases[0][1], qpos)  # warm-up: first calls allocate
    q_start = hsr.whole_body_q(qpos)
    travel = np.array([0.6, 0.6, math.pi / 2])  # IKConfig.base_travel, before and after
    q_ref = np.concatenate([q_start[:3], [NEUTRAL[n] for n in ARM_JOINTS]])
    reach_ms, far_ms, pos_errs, rot_errs, posture = [], [], [0.0], [0.0], []
    successes = {"top": 0, "side": 0, "unreachable": 0}
    outside_limits = 0
    for kind, T in tqdm(cases, desc="ik bench", unit="target"):
        t0 = time.perf_counter()
        results = ik.solve_all(T, qpos)
        ms = 1e3 * (time.perf_counter() - t0)
        (far_ms if kind == "unreachable" else reach_ms).append(ms)
        for r in results:
            q = np.asarray(r.qpos)
            inside = np.all(q[3:] >= hsr.wb_lower[3:]) and np.all(q[3:] <= hsr.wb_upper[3:])
            inside &= bool(np.all(np.abs(q[:3] - q_start[:3]) <= travel + 1e-9))
            outside_limits += not inside
        best = results[0]
        if best.success:
            successes[kind] += 1
            full = qpos.copy()
            full[hsr.wb_qpos_adr] = best.qpos
            pos, rot = _fk_errors(model, full, T)
            pos_errs.append(pos)
            rot_errs.append(rot)
            posture.append(round(float(POSTURE_WEIGHTS @ (best.qpos - q_ref) ** 2), 6))
    scene.close()
    return {
        "reachable_targets": N_TOP + N_SIDE,
        "unreachable_targets": len(UNREACHABLE),
        "solve_ms_median": round(float(np.median(reach_ms)), 3),
        "solve_ms_p90": round(float(np.percentile(reach_ms, 90)), 3),
        "unreachable_ms_median": round(float(np.median(far_ms)), 3),
        "successes": successes["top"] + successes["side"],
        "successes_top": successes["top"],
        "successes_side": successes["side"],
        "unreachable_successes": successes["unreachable"],
        "max_position_error_m": float(max(pos_errs)),
        "max_rotation_error_deg": math.degrees(max(rot_errs)),
        "solutions_outside_limits": int(outside_limits),
        "posture_cost_mean": round(float(np.mean(posture)), 6),
        "posture_costs": posture,  # of each reached target's chosen solution, in order
    }


def _git(*args: str) -> str:
    """``git -C REPO ARGS``'s output (its own: this file also runs on older commits' worktrees)."""
    done = subprocess.run(["git", "-C", str(REPO), *args], capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(done.stderr.strip().splitlines()[-1] if done.stderr else "git failed")
    return done.stdout.strip()


def benchmark_at(commit: str) -> dict:
    """:func:`benchmark` of the solver at git ``commit`` (full hash), in a subprocess on a
    worktree."""
    tree = Path(tempfile.gettempdir()) / f"ik-bench-{commit[:12]}"
    if not tree.exists():
        _git("worktree", "add", "--detach", str(tree), commit)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "before.json"
        code = (
            "import runpy, sys; path = sys.argv[2]; sys.argv = ['ik_bench', '--json', sys.argv[1]]; "
            "runpy.run_path(path, run_name='__main__')"
        )
        env = {**os.environ, "PYTHONPATH": str(tree)}
        cmd = [sys.executable, "-c", code, str(out), str(Path(__file__).resolve())]
        subprocess.run(cmd, cwd=tree, env=env, check=True, stdout=subprocess.DEVNULL)
        report = json.loads(out.read_text())
    return {**report, "commit": commit[:12]}  # the worktree's, not the checkout's HEAD


def _posture_change(before: list[float], after: list[float]) -> dict:
    """How the chosen solutions' posture costs moved, target by target (when both reached the
    same targets): how many rose or fell by over 1e-3, and the largest rise, absolute and
    relative."""
    if len(before) != len(after):
        return {}
    diff = np.asarray(after) - np.asarray(before)
    return {
        "posture_cost_rose": int(np.sum(diff > 1e-3)),
        "posture_cost_fell": int(np.sum(diff < -1e-3)),
        "posture_cost_largest_rise": round(float(diff.max()), 6),
        "posture_cost_largest_rise_rel": round(float(np.max(diff / np.maximum(before, 1e-9))), 6),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m robot.ik_bench",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--json", default=None, help="write the report here")
    parser.add_argument("--before", default=None, metavar="REF", help="also bench commit REF")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if args.before:
        try:
            commit = _git("rev-parse", "--verify", f"{args.before}^{{commit}}")
        except RuntimeError as error:
            print(
                f"ik_bench: --before {args.before}: {error} (give a commit of this repository)",
                file=sys.stderr,
            )
            return 2
    report = {"commit": _git("rev-parse", "--short=12", "HEAD"), **benchmark()}
    if args.before:
        before = benchmark_at(commit)
        report = {
            "after": report,
            "before": before,
            "speedup_median": round(before["solve_ms_median"] / report["solve_ms_median"], 1),
            **_posture_change(before["posture_costs"], report["posture_costs"]),
        }
    print(json.dumps(report, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
