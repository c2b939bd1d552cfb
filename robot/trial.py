"""One simulated grasp trial, decided by physics (the paper's robot protocol).

1. The scene is reset: robot neutral, the object dropped in a random stable pose and settled.
2. The head camera's depth is rendered (optionally through the structured-light sensor model,
   ``robot/sensor.py``).
3. The object is segmented from the depth alone (RANSAC table plane, points above it, cluster).
4. The method proposes grasps; candidates wider than the hand, unreachable by whole-body IK, or
   whose hand collides with the table or object at the grasp or pre-grasp (even when backed off
   up to 1 cm along the approach) are passed over, best first, up to ``max_candidates``.
5. The first feasible one is executed (pre-grasp 0.2 m back, straight approach, close with
   limited force, lift 5 cm, hold) and judged: fingers not closed fully and the object held.

Every failure has a reason: 'no-proposal' (segmentation or method found nothing), 'unreachable',
'collision', 'missed', 'slipped', 'unstable', 'error', and for a user's method 'method-error' (it
raised) and 'bad-proposal' (it returned what is not grasps). Nothing raises out of a trial.
"""

from __future__ import annotations

import time
import traceback
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np

from render.objects import MAX_GRASP_WIDTH
from robot.baselines import Candidate
from robot.execution import check_grasp, execute_grasp
from robot.ik import WholeBodyIK
from robot.observation import Observation
from robot.scene import Scene
from robot.segmentation import SegmentationError, segment_object
from robot.sensor import structured_light_depth

DEFAULT_MAX_CANDIDATES = 10


@dataclass
class TrialRecord:
    """What one trial did, JSON-ready (metres, seconds, camera/world frames as named);
    ``ik_ms``: the wall time of each whole-body IK solve (``WholeBodyIK.solve_all``) of the
    trial, milliseconds."""

    trial_id: str
    method: str
    object_id: str
    class_name: str
    pose_index: int
    seed: int
    success: bool
    reason: str
    candidates: int = 0
    tried: int = 0
    proposer: str = ""
    nearest_distance: float | None = None
    width: float | None = None
    T_world_grasp: list | None = None
    finger_gap_m: float | None = None
    lifted_m: float | None = None
    detail: str = ""
    seconds: dict[str, float] = field(default_factory=dict)
    ik_ms: list[float] = field(default_factory=list)

    def to_json(self) -> dict:
        return asdict(self)


RETREATS_M = (0.0, 0.003, 0.006, 0.01)  # how far a colliding grasp may back off its approach


def feasible_pose(
    scene: Scene, T_world_camera: np.ndarray, candidate: Candidate, ik: WholeBodyIK | None = None
) -> tuple[np.ndarray, str | None]:
    """(T_cam_grasp, None) of the candidate, or of it backed off up to 1 cm along its approach
    when only that clears the table and object (fingertips a few millimetres too deep, as a
    real robot's grasp executor allows); else (the candidate's pose, the first reason)."""
    first = None
    for retreat in RETREATS_M:
        T_cam = candidate.T_cam_grasp.copy()
        T_cam[:3, 3] -= retreat * T_cam[:3, 2]
        reason = check_grasp(scene, T_world_camera @ T_cam, candidate.width, ik=ik)
        if reason is None:
            return T_cam, None
        first = first or reason
        if reason != "collision":
            break
    return candidate.T_cam_grasp, first


SENSOR_STREAM = 0x5E50  # keys the sensor's random stream apart from others seeded alike


def observe(scene: Scene, noise_seed: int | None) -> np.ndarray:
    """(480, 640) float32 head-camera depth in metres (0 = no return): ideal, or through the
    structured-light sensor model (``robot.sensor``) with randomness from ``noise_seed`` (its
    own stream: a trial seeds segmentation and proposals with the same number)."""
    depth = scene.head_depth()
    if noise_seed is not None:
        rng = np.random.default_rng((SENSOR_STREAM, noise_seed))
        depth = structured_light_depth(depth, scene.K, rng)
    return depth


def run_trial(
    scene: Scene,
    method,
    trial_id: str,
    pose_index: int,
    seed: int,
    *,
    noise: bool = False,
    max_candidates: int = DEFAULT_MAX_CANDIDATES,
    keep_bottom: bool = False,
    observer: Callable[[str], None] | None = None,
    on_success: Callable[[Observation, np.ndarray, float], None] | None = None,
) -> TrialRecord:
    """Run one trial of ``method`` on ``scene`` (reset with ``seed``); see the module docstring.

    ``on_success(observation, T_cam_grasp, width)`` is called after a successful grasp with what
    the method saw and the grasp that worked, in the camera frame of the observation
    (incremental learning stores it). ``keep_bottom``: segmentation's (``robot/footprint.py``).
    """
    seconds: dict[str, float] = {}
    t = time.perf_counter()

    def tick(stage: str) -> None:
        nonlocal t
        now = time.perf_counter()
        seconds[stage] = round(now - t, 4)
        t = now

    record = TrialRecord(
        trial_id,
        method.name,
        scene.obj.object_id,
        scene.obj.class_name,
        pose_index,
        seed,
        False,
        "error",
        seconds=seconds,
    )
    ik = WholeBodyIK(scene.model, scene.hsr)
    try:
        scene.reset(seed)
        tick("reset")
        depth = observe(scene, seed if noise else None)
        tick("render")
        try:
            segmentation = segment_object(depth, scene.K, rng_seed=seed, keep_bottom=keep_bottom)
        except SegmentationError as error:
            record.reason, record.detail = "no-proposal", f"segmentation: {error}"
            return record
        tick("segment")
        observation = Observation(depth, scene.K, segmentation, scene.T_world_camera())
        proposals = method.propose(observation, np.random.default_rng(seed))
        tick("propose")
        record.candidates = len(proposals.candidates)
        record.proposer = proposals.source
        record.nearest_distance = (
            None if not np.isfinite(proposals.nearest_distance) else proposals.nearest_distance
        )
        if not proposals.candidates:
            failure = proposals.failure or ("no-proposal", f"{method.name} proposed nothing")
            record.reason, record.detail = failure
            return record
        T_world_camera = scene.T_world_camera()
        chosen, first_reason = None, None
        for candidate in proposals.candidates[:max_candidates]:
            record.tried += 1
            if candidate.width > MAX_GRASP_WIDTH:
                first_reason = first_reason or "too-wide"
                continue
            T_cam, reason = feasible_pose(scene, T_world_camera, candidate, ik)
            if reason is None:
                chosen = Candidate(T_cam, candidate.width, candidate.score, candidate.kind)
                break
            first_reason = first_reason or reason
        tick("select")
        if chosen is None:
            record.reason = "no-proposal" if first_reason == "too-wide" else first_reason
            record.detail = f"none of {record.tried} candidates was feasible ({first_reason} first)"
            return record
        T_world, width = T_world_camera @ chosen.T_cam_grasp, float(chosen.width)
        record.T_world_grasp, record.width = T_world.tolist(), width
        outcome = execute_grasp(scene, T_world, width, ik=ik, observer=observer)
        tick("execute")
        record.success, record.reason = outcome.success, outcome.reason
        record.finger_gap_m, record.lifted_m = outcome.finger_gap_m, outcome.lifted_m
        record.detail = outcome.detail
        if outcome.success and on_success is not None:
            on_success(observation, chosen.T_cam_grasp, width)
    except Exception as error:  # a trial that fails inside is a failure, never a crash
        record.success, record.reason = False, "error"
        record.detail = f"{type(error).__name__}: {error}\n{traceback.format_exc(limit=3)}"
    finally:
        record.ik_ms = [round(ms, 3) for ms in ik.solve_ms]
    return record
