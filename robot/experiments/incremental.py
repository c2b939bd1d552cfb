"""Incremental learning: objects of classes absent from the database; the baseline until the
nearest feature distance drops below a threshold, then DGCM-Net (the baseline again for the
attempt after a DGCM-Net failure); every success is stored; at least
``incremental_attempts`` attempts, and on until ten follow the second success. With
``learn_from_failures`` every failed attempt is stored too, as a negative experience, and the
candidates that repeat a stored failure are tried last (:mod:`robot.failure_aware`). With
``incremental_same_pose`` every attempt on an object starts from the same pose and noise (its
first attempt's seed): a failure repeats unless something learnt changes the grasp."""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import ml_collections
import numpy as np
from tqdm import tqdm

from robot.experiments.plots import plot_incremental
from robot.experiments.prior_experience import (
    failure_recorder,
    open_or_create_database,
    prior_experience,
    success_recorder,
)
from robot.experiments.records import (
    INCREMENTAL_FIELDS,
    RecordLog,
    forget_unrecorded,
    protocol_objects,
    run_settings,
    transfer_settings,
)
from robot.experiments.trials import trial_seed
from robot.methods import make_method
from robot.scene import Scene
from robot.trial import run_trial

RATE_WINDOW = 10  # the target: success over the ten attempts after the second success


def second_success_rate(successes: Sequence[bool], window: int = RATE_WINDOW) -> float | None:
    """Success rate over the ``window`` attempts after the second success (fewer if the run
    ended sooner; None before it)."""
    hits = [k for k, s in enumerate(successes) if s]
    if len(hits) < 2 or hits[1] + 1 >= len(successes):
        return None
    after = successes[hits[1] + 1 : hits[1] + 1 + window]
    return float(np.mean(after))


def attempts_needed(successes: Sequence[bool], minimum: int, window: int = RATE_WINDOW) -> int:
    """How many attempts the incremental run makes, given the outcomes so far: at least
    ``minimum``, and on until ``window`` attempts follow the second success, but never more
    than ``minimum + window`` (an object that is hardly ever grasped stops at ``minimum``)."""
    hits = [k for k, s in enumerate(successes) if s]
    if len(hits) < 2:
        return minimum
    return min(max(minimum, hits[1] + 1 + window), minimum + window)


def attempts_to_first_success(successes: Sequence[bool]) -> int:
    """1 + the index of the first success; an object never grasped counts its attempts + 1 (a
    lower bound on what it would need)."""
    return next((k + 1 for k, s in enumerate(successes) if s), len(successes) + 1)


def run_incremental(config: ml_collections.ConfigDict, model_path: str, out: Path) -> dict:
    """The incremental experiment (see the module docstring); returns the JSON summary."""
    from dgcmjax.experience.failures import FailureMemory
    from dgcmjax.network.loading import load_model, model_fingerprint
    from robot.failure_aware import FailureAware
    from robot.methods import DgcmMethod, IncrementalMethod

    out = Path(out)
    model = load_model(model_path)
    settings = run_settings(config, INCREMENTAL_FIELDS, model=model_fingerprint(model_path))
    base = prior_experience(config, model, model_path, out)
    snapshot = base.export(out / "incremental" / "prior.sqlite")
    base.close()
    learn = bool(config.learn_from_failures)
    summary: dict = {
        "switch_distance": config.switch_distance,
        "same_pose": bool(config.incremental_same_pose),
        "learn_from_failures": learn,
        "objects": {},
    }
    targets = protocol_objects(
        config.incremental_objects, config.incremental_instances, config.library_seed
    )
    for index, obj in enumerate(targets):
        directory = out / "incremental" / obj.object_id
        log = RecordLog(directory / "attempts.jsonl", settings)
        db = open_or_create_database(directory / "experiences", model, Path(model_path))
        if len(db) == 0:
            db.import_file(snapshot)
        forget_unrecorded(db, log, (f"{obj.object_id}/",))  # what a killed attempt stored
        baseline = make_method(config.incremental_baseline)
        method = IncrementalMethod(
            DgcmMethod(model, db, transfer_settings(config)), baseline, config.switch_distance
        )
        scene = Scene(obj)
        if learn:
            memory = FailureMemory(model, db, settings=transfer_settings(config))
            method = FailureAware(method, memory, camera_pose=scene.T_world_camera)
        successes: list[bool] = []
        progress = tqdm(desc=obj.object_id, unit="try", total=config.incremental_attempts)
        while len(successes) < (needed := attempts_needed(successes, config.incremental_attempts)):
            progress.total = needed
            attempt = len(successes)
            trial_id = f"{obj.object_id}/{attempt}"
            if trial_id in log.records:
                done = log.records[trial_id]
                method.record_outcome(done["proposer"], bool(done["success"]))
                successes.append(bool(done["success"]))
                progress.update()
                continue
            seed = trial_seed(config, 500 + index, 0 if config.incremental_same_pose else attempt)
            record = run_trial(
                scene,
                method,
                trial_id,
                attempt,
                seed,
                noise=config.depth_noise,
                max_candidates=config.max_candidates,
                keep_bottom=config.keep_bottom,
                on_success=success_recorder(db, model, obj, trial_id),
            )
            extra = {}
            if learn:
                recorder = failure_recorder(db, model, obj, trial_id)
                extra["failure_stored"] = method.remember_failure(record, recorder)
                extra["rejected"] = method.last_rejected
            log.append(record, extra)
            method.record_outcome(record.proposer, bool(record.success))
            successes.append(bool(record.success))
            progress.update()
        progress.close()
        scene.close()
        db.close()
        rows = [log.records[f"{obj.object_id}/{a}"] for a in range(len(successes))]
        summary["objects"][obj.object_id] = {
            "class_name": obj.class_name,
            "success": successes,
            "nearest_distance": [r["nearest_distance"] for r in rows],
            "proposer": [r["proposer"] for r in rows],
            "rate_after_second_success": second_success_rate(successes),
            "attempts_to_first_success": attempts_to_first_success(successes),
            "failures": dict(Counter(r["reason"] for r in rows if not r["success"])),
            "failures_stored": sum(bool(r.get("failure_stored")) for r in rows),
            "candidates_demoted": sum(r.get("rejected", 0) for r in rows),
        }
    rates = [o["rate_after_second_success"] for o in summary["objects"].values()]
    known = [r for r in rates if r is not None]
    summary["mean_rate_after_second_success"] = float(np.mean(known)) if known else None
    objects = summary["objects"].values()
    firsts = [o["attempts_to_first_success"] for o in objects]
    attempts = [s for o in objects for s in o["success"]]
    summary["mean_attempts_to_first_success"] = float(np.mean(firsts)) if firsts else None
    summary["success_rate"] = float(np.mean(attempts)) if attempts else None
    summary["attempts"] = len(attempts)
    plot_incremental(summary, out / "incremental.png")
    summary["plot"] = str(out / "incremental.png")
    return summary
