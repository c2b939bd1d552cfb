"""The record log and success tables of the trial experiments: the protocol's objects and transfer
settings, the append-only JSON-lines record log (a rerun resumes), the success table in the shape
of the paper's Table 2 and the median seconds per trial stage."""

from __future__ import annotations

import dataclasses
import json
import os
from collections import Counter, defaultdict
from collections.abc import Iterable, Sequence
from pathlib import Path

import ml_collections
import numpy as np

from dgcmjax.experience.transfer import DEFAULT_SETTINGS, TransferSettings
from render.objects import ObjectModel, load_mesh_file, make_procedural
from render.objects.spec import spec_items
from robot.trial import TrialRecord

# ------------------------------------------------------------------------------------ objects


def protocol_objects(spec: str, instances: Sequence[int], seed: int) -> list[ObjectModel]:
    """Objects of a spec (the data config's ``objects`` syntax): class names at the given
    instance numbers, ``PATH:CLASS`` items as loaded."""
    objects = []
    for name, label in spec_items(spec):
        if label is None:
            objects += [make_procedural(name, int(i), seed) for i in instances]
        else:
            objects.append(load_mesh_file(name, label))
    return objects


def transfer_settings(config: ml_collections.ConfigDict) -> TransferSettings:
    """The grasp-transfer settings of a trial config (its ``transfer_*`` fields).

    Raises:
        ValueError: a share outside [0, 1] (the message names the field).
    """
    try:
        return dataclasses.replace(
            DEFAULT_SETTINGS,
            roi_share=config.transfer_roi_share,
            object_icp=bool(config.transfer_object_icp),
        )
    except ValueError as error:
        raise ValueError(f"--config.transfer_roi_share: {error}") from None


# ------------------------------------------------------------------------------------ results


def _parses(line: str) -> bool:
    try:
        json.loads(line)
    except json.JSONDecodeError:
        return False
    return True


#: The config fields any attempt's outcome depends on, given its id and the prior experience
#: (:data:`PRIOR_FIELDS`).
ATTEMPT_FIELDS = (
    "target_instances",
    "library_seed",
    "seed",
    "depth_noise",
    "transfer_roi_share",
    "transfer_object_icp",
    "max_candidates",
    "keep_bottom",
)
#: The same for a trial: a trial's seed follows its object's place in the protocol,
#: ``config.objects`` (``trials.seed_indices``), so the protocol is kept; ``--objects`` only
#: picks some of its trials, and ``poses_per_object`` only adds trials.
TRIAL_FIELDS = ("objects", *ATTEMPT_FIELDS)
#: The same for an incremental attempt (its seeds follow ``incremental_objects``;
#: ``incremental_attempts`` only adds attempts).
INCREMENTAL_FIELDS = (
    *ATTEMPT_FIELDS,
    "incremental_objects",
    "incremental_instances",
    "incremental_baseline",
    "switch_distance",
    "learn_from_failures",
    "incremental_same_pose",
)
#: The config fields the prior experience database (``OUT/experiences``) is built from.
PRIOR_FIELDS = (
    "objects",
    "experience_instances",
    "experience_views",
    "experience_grasps",
    "experience_trials",
    "experience_baseline",
    "verify_annotations",
    "library_seed",
    "seed",
    "depth_noise",
    "keep_bottom",
)
#: Fields added to the kept settings after results had kept theirs, with the value all earlier
#: results were made at: a result that did not record one resumes while it is that value.
ADDED_SETTINGS = {
    "keep_bottom": False,
    "learn_from_failures": False,
    "incremental_same_pose": False,
}


def run_settings(config: ml_collections.ConfigDict, fields: Sequence[str], **extra) -> dict:
    """The ``fields`` of ``config`` and ``extra`` as JSON values: what a result was made with."""
    chosen = {name: config[name] for name in fields} | extra
    return json.loads(json.dumps(chosen))


def keep_settings(where: Path, settings: dict, results: Path, has_results: bool) -> None:
    """Write ``settings`` to ``where`` while ``results`` (a log or database) holds nothing
    (not ``has_results``); otherwise check them against those kept (results made before settings
    were kept are taken as they are).

    Raises:
        ValueError: ``results`` were made with other settings (the message names each).
    """
    from render.tempfiles import replace_atomic

    if not has_results:
        where.parent.mkdir(parents=True, exist_ok=True)
        replace_atomic(where, (json.dumps(settings, indent=1) + "\n").encode())
        return
    if not where.exists():
        return
    before = {name: value for name, value in ADDED_SETTINGS.items() if name in settings}
    before |= json.loads(where.read_text())
    changed = []
    for name in sorted(before.keys() | settings.keys()):
        if before.get(name) != settings.get(name):
            then = f"{before[name]!r} then" if name in before else "not recorded then"
            changed.append(f"{name} {then}, {settings.get(name)!r} now")
    if changed:
        raise ValueError(
            f"{results} was made with other settings ({'; '.join(changed)}): pass a fresh "
            f"--out, or delete {results} and {where} to make it again"
        )


def settings_path(results: Path) -> Path:
    """Where the settings of ``results`` are kept: ``trials-dgcm.jsonl`` ->
    ``trials-dgcm.settings.json``, ``experiences`` -> ``experiences.settings.json``."""
    return results.with_name(results.name.removesuffix(".jsonl") + ".settings.json")


class RecordLog:
    """Append-only JSON-lines file of trial records. A torn last line (a run killed mid-write)
    is dropped on opening, so the next record starts on a line of its own.

    With ``settings`` (:func:`run_settings`), the log resumes only under the settings it was
    started with (:func:`keep_settings`, kept at :func:`settings_path`).

    Raises:
        ValueError: the log holds records run with other settings (the message names them).
    """

    def __init__(self, path: Path, settings: dict | None = None) -> None:
        self.path = Path(path)
        self.records: dict[str, dict] = {}
        if self.path.exists():
            self._read()
        if settings is not None:
            keep_settings(settings_path(self.path), settings, self.path, bool(self.records))

    def _read(self) -> None:
        text = self.path.read_text()
        lines = text.splitlines()
        for line in lines:
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue
            self.records[record["trial_id"]] = record
        if text and not text.endswith("\n"):  # keep the last line only if it parsed
            from render.tempfiles import replace_atomic

            kept = lines if _parses(lines[-1]) else lines[:-1]
            replace_atomic(self.path, "".join(line + "\n" for line in kept).encode())

    def append(self, record: TrialRecord, extra: dict | None = None) -> None:
        """Write ``record`` as one line, with ``extra``'s keys added to its row (e.g. what a
        replay needs: see ``robot.experiments.trials.replay_fields``)."""
        row = {**record.to_json(), **(extra or {})}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "a") as f:
            f.write(json.dumps(row) + "\n")
            f.flush()
            os.fsync(f.fileno())
        self.records[record.trial_id] = row


def success_table(records: Iterable[dict]) -> dict:
    """{"success": {CLASS: rate, ..., "overall": rate}, "failures": {REASON: count}, "trials": n}."""
    by_class: dict[str, list[bool]] = defaultdict(list)
    failures: Counter = Counter()
    rows = list(records)
    for r in rows:
        by_class[r["class_name"]].append(bool(r["success"]))
        if not r["success"]:
            failures[r["reason"]] += 1
    success = {name: float(np.mean(v)) for name, v in sorted(by_class.items())}
    success["overall"] = float(np.mean([r["success"] for r in rows])) if rows else 0.0
    return {"success": success, "failures": dict(failures), "trials": len(rows)}


def format_table(table: dict, method: str) -> str:
    """The success table as text, in the shape of the paper's Table 2."""
    names = [k for k in table["success"] if k != "overall"] + ["overall"]
    head = "method     " + " ".join(f"{n:>8s}" for n in names)
    row = f"{method:10s} " + " ".join(f"{table['success'][n]:8.2f}" for n in names)
    return f"{head}\n{row}"


def stage_medians(records: Sequence[dict]) -> dict[str, float]:
    """Median seconds per trial stage."""
    stages: dict[str, list[float]] = defaultdict(list)
    for r in records:
        for name, seconds in r.get("seconds", {}).items():
            stages[name].append(seconds)
    return {name: round(float(np.median(v)), 3) for name, v in stages.items()}


def forget_unrecorded(db, log: RecordLog, prefixes: Sequence[str]) -> int:
    """Remove from ``db`` every grasp that a trial of ``log`` stored (source ``trial:<id>`` or
    ``trial:<id>/<attempt>``, ``<id>`` starting with one of ``prefixes``) and whose record the
    log never got: a run killed mid-trial runs that trial again from its start, which stores it
    anew. Returns how many grasps went."""
    removed, runs = 0, tuple(f"trial:{prefix}" for prefix in prefixes)
    for group in db.groups():
        if not (group.source or "").startswith(runs):
            continue
        parts = group.source.removeprefix("trial:").split("/")
        if not any("/".join(parts[:n]) in log.records for n in range(1, len(parts) + 1)):
            db.remove_group(group.group)
            removed += 1
    return removed
