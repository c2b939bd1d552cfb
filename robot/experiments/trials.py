"""The trial protocol of Table 2 (paper section "Robot Experiments"): classes x instances x
poses, the same seeds and poses for every method, records appended as they finish (a rerun
resumes), a success table."""

from __future__ import annotations

import time
import zlib
from collections.abc import Sequence
from pathlib import Path

import ml_collections
import mujoco
import numpy as np
from tqdm import tqdm

from render.objects import ObjectModel
from robot.experiments.candidate_log import CandidateLog
from robot.experiments.prior_experience import load_model_and_store
from robot.experiments.records import (
    TRIAL_FIELDS,
    RecordLog,
    protocol_objects,
    run_settings,
    stage_medians,
    success_table,
    transfer_settings,
)
from robot.experiments.video import write_gif
from robot.methods import MODEL_METHODS, make_method
from robot.scene import Scene
from robot.trial import TrialRecord, run_trial


def trial_seed(config: ml_collections.ConfigDict, object_index: int, pose: int) -> int:
    """The seed of a trial: the same for every method (same pose, same noise)."""
    return int(config.seed) * 1_000_003 + 1009 * object_index + pose


def seed_indices(
    config: ml_collections.ConfigDict, targets: Sequence[ObjectModel], spec: str
) -> list[int]:
    """Each of the ``targets`` of the objects ``spec``: its ``object_index`` for
    :func:`trial_seed`, its place among the protocol's targets (``config.objects`` at
    ``config.target_instances``), so that a run of some of them (``--objects mug``) repeats the
    protocol's very trials; an object outside the protocol gets an index after them from a hash
    of its id, whatever else is run with it."""
    if spec == config.objects:
        return list(range(len(targets)))
    protocol = (
        protocol_objects(config.objects, config.target_instances, config.library_seed)
        if config.objects
        else []
    )
    place = {obj.object_id: k for k, obj in enumerate(protocol)}
    outside = len(protocol) + 1
    return [
        place.get(obj.object_id, outside + zlib.crc32(obj.object_id.encode()) % 100_000)
        for obj in targets
    ]


def replay_fields(scene: Scene, record: TrialRecord, phases: dict[str, list[float]]) -> dict:
    """What ``evaluate.py trials --view`` needs to replay ``record``, a trial just run on
    ``scene``: the object's ``source`` (``make_procedural``'s or a mesh file's absolute path) and
    the scene's ``qpos`` (the model's joint positions, metres and radians, the object's free joint
    included): 'rest', the home posture with the object where it settled (absent when the reset
    failed); as last observed in each phase of the execution (``phases``, every
    ``ExecutionConfig.observe_every`` simulated seconds; 'close' is the hand closing at the
    grasp); and 'end', when the trial ended."""
    qpos: dict[str, list[float]] = {}
    if "reset" in record.seconds:  # the reset finished: scene.rest_pose is this trial's
        rest = np.array(scene.home_qpos, dtype=np.float64)
        a = scene.object_qpos_adr
        rest[a : a + 3] = scene.rest_pose[:3, 3]
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(scene.rest_pose[:3, :3]).ravel())
        rest[a + 3 : a + 7] = quat
        qpos["rest"] = rest.tolist()
    qpos.update(phases)
    qpos["end"] = scene.data.qpos.tolist()
    return {"object_source": scene.obj.source, "qpos": qpos}


def run_trials(
    config: ml_collections.ConfigDict,
    method_name: str,
    out: Path,
    model_path: str | None = None,
    objects: str | None = None,
    video: Path | None = None,
    log_candidates: bool = False,
) -> dict:
    """The trial protocol for one method; returns the JSON summary (see evaluate.py). With
    ``log_candidates``, every trial's candidate sets go to ``OUT/candidates-<method>.jsonl``
    (:mod:`robot.experiments.candidate_log`)."""
    from dgcmjax.network.loading import model_fingerprint

    out = Path(out)
    spec = objects or config.objects
    targets = protocol_objects(spec, config.target_instances, config.library_seed)
    uses_model = method_name in MODEL_METHODS and model_path and Path(model_path).is_file()
    settings = run_settings(
        config, TRIAL_FIELDS, model=model_fingerprint(model_path) if uses_model else None
    )
    log = RecordLog(out / f"trials-{method_name}.jsonl", settings)  # before any work
    model, store = load_model_and_store(config, method_name, model_path, out)
    method = make_method(method_name, model, store, transfer_settings(config))
    if log_candidates:
        method = CandidateLog(
            method, out / f"candidates-{method_name}.jsonl", config.max_candidates
        )
    frames: list[np.ndarray] = []
    started, ran = time.perf_counter(), 0
    total = len(targets) * config.poses_per_object
    bar = tqdm(total=total, desc=f"trials ({method_name})", unit="trial")
    for index, obj in zip(seed_indices(config, targets, spec), targets, strict=True):
        pending = [
            p for p in range(config.poses_per_object) if f"{obj.object_id}/{p}" not in log.records
        ]
        bar.update(config.poses_per_object - len(pending))
        if not pending:
            continue
        scene = Scene(obj)
        if log_candidates:
            method.scene = scene
        for pose in pending:
            film = video is not None and not frames
            phases: dict[str, list[float]] = {}

            def observer(phase: str, scene=scene, film=film, phases=phases) -> None:
                phases[phase] = scene.data.qpos.tolist()  # the last seen in each phase
                if film:
                    frames.append(scene.render_external(480, 360))

            record = run_trial(
                scene,
                method,
                f"{obj.object_id}/{pose}",
                pose,
                trial_seed(config, index, pose),
                noise=config.depth_noise,
                max_candidates=config.max_candidates,
                keep_bottom=config.keep_bottom,
                observer=observer,
            )
            log.append(record, replay_fields(scene, record, phases))
            if log_candidates:
                method.write(record)
            ran += 1
            bar.update(1)
            bar.set_postfix(
                success=f"{success_table(log.records.values())['success']['overall']:.2f}"
            )
        scene.close()
    bar.close()
    if store is not None:
        store.close()
    elapsed = time.perf_counter() - started
    records = [
        log.records[f"{o.object_id}/{p}"] for o in targets for p in range(config.poses_per_object)
    ]
    table = success_table(records)
    ik_ms = [ms for r in records for ms in r.get("ik_ms", [])]  # each IK solve of the run
    summary = {
        "method": method_name,
        **table,
        "trials_per_min": 60.0 * ran / elapsed if ran else None,
        "stage_seconds": stage_medians(records),
        "ik_ms_median": round(float(np.median(ik_ms)), 3) if ik_ms else None,
        "records": str(log.path),
    }
    if video is not None and frames:
        write_gif(frames, video)
        summary["video"] = str(video)
    return summary
