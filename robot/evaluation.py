"""Simulated grasp-trial experiments (paper section "Robot Experiments"), behind ``evaluate.py``.

- :func:`run_trials`: the protocol of Table 2: classes x instances x poses, the same seeds and
  poses for every method, records appended as they finish (a rerun resumes), a success table.
- :func:`run_incremental`: objects of classes absent from the database; the baseline until the
  nearest feature distance drops below a threshold, then DGCM-Net; every success is stored; at
  least ``incremental_attempts`` attempts, and on until ten follow the second success.
- :func:`build_experience_database`: the robot's prior experience: annotated head-camera views of
  objects that are not trial targets (segmented exactly as trial inputs are).

Frames: world (MuJoCo, z up, metres), head camera (OpenCV).
"""

from __future__ import annotations

import json
import os
import time
from collections import Counter, defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import ml_collections
import numpy as np
from tqdm import tqdm

from dgcmjax.offline import annotation_grasp
from render.camera import HSR_HEAD
from render.objects import ObjectModel, load_mesh_file, make_procedural
from render.objects.spec import spec_items
from robot.execution import check_grasp, execute_grasp
from robot.methods import Observation, make_method
from robot.scene import Scene
from robot.segmentation import SegmentationError, segment_object
from robot.trial import TrialRecord, observe, run_trial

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


# ------------------------------------------------------------------------------------ results


def _parses(line: str) -> bool:
    try:
        json.loads(line)
    except json.JSONDecodeError:
        return False
    return True


class RecordLog:
    """Append-only JSON-lines file of trial records. A torn last line (a run killed mid-write)
    is dropped on opening, so the next record starts on a line of its own."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.records: dict[str, dict] = {}
        if not self.path.exists():
            return
        text = self.path.read_text()
        lines = text.splitlines()
        for line in lines:
            try:
                record = json.loads(line)
            except json.JSONDecodeError:
                continue
            self.records[record["trial_id"]] = record
        if text and not text.endswith("\n"):  # keep the last line only if it parsed
            from render.manifest import atomic_write_bytes

            kept = lines if _parses(lines[-1]) else lines[:-1]
            atomic_write_bytes(self.path, "".join(line + "\n" for line in kept).encode())

    def append(self, record: TrialRecord) -> None:
        row = record.to_json()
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


# ------------------------------------------------------------------------------------ experience


@dataclass
class AnnotatedView:
    """A head-camera view of an object on the table with an annotated grasp (camera frame)."""

    observation: Observation
    T_cam_grasp: np.ndarray
    width: float
    object_id: str
    class_name: str


def observe_on_table(scene: Scene, seed: int) -> Observation:
    """Reset ``scene`` with ``seed``, look with the head camera and segment the object.

    Raises:
        SegmentationError: the object could not be segmented.
    """
    scene.reset(seed)
    depth = observe(scene, None)
    return Observation(depth, scene.K, segment_object(depth, scene.K, rng_seed=seed))


def camera_from_object(scene: Scene) -> np.ndarray:
    """(4, 4) ``T_cam_obj``: the object where it rests now, in the head camera's frame."""
    return np.linalg.inv(scene.T_world_camera()) @ scene.object_pose()


def annotations_in_camera(scene: Scene, kinds: Sequence[str]) -> list[tuple[np.ndarray, float]]:
    """(T_cam_grasp, width) of every annotated grasp of the object of one of ``kinds``, where
    the object rests now."""
    T_cam_obj = camera_from_object(scene)
    return [(T_cam_obj @ g.T_obj_grasp, g.width) for g in scene.obj.grasps if g.kind in kinds]


def annotated_view(scene: Scene, seed: int, kind: str = "top") -> AnnotatedView:
    """A view of the object on the table with its canonical (first) grasp of ``kind``.

    Raises:
        SegmentationError: the object could not be segmented.
    """
    observation = observe_on_table(scene, seed)
    grasp = annotation_grasp(scene.obj, kind)
    T_cam = camera_from_object(scene) @ grasp.T_obj_grasp
    return AnnotatedView(observation, T_cam, grasp.width, scene.obj.object_id, scene.obj.class_name)


def store_view(db, model, view: AnnotatedView, source: str) -> list[int]:
    """Add an annotated (or successful) view to an experience database with its duplicates."""
    from dgcmjax.experience import group_from_image

    obs = view.observation
    rows = group_from_image(
        model,
        obs.depth,
        obs.segmentation.mask,
        obs.K,
        view.T_cam_grasp,
        view.width,
        object_id=view.object_id,
        class_name=view.class_name,
        source=source,
    )
    return db.add_group(rows)


def open_or_create_database(directory: Path, model, model_path: Path):
    """The experience database in ``directory`` for ``model`` (created when absent)."""
    from dgcmjax.experience_db import ExperienceDB
    from dgcmjax.inference import model_fingerprint

    cfg = model.config
    return ExperienceDB.open_or_create(
        directory, model_fingerprint(model_path), cfg.descriptor_dim, cfg.crop_size
    )


def build_experience_database(
    directory: Path,
    model,
    model_path: Path,
    objects: Sequence[ObjectModel],
    views_per_object: int,
    seed: int,
    kinds: Sequence[str] = ("top",),
    baseline_trials: int = 0,
    baseline: str = "antipodal",
    verify: bool = False,
):
    """The prior experience of a trial protocol, from objects that are never trial targets.

    Each object gives ``views_per_object`` head-camera views, stored once per annotated grasp of
    ``kinds`` (the paper's database holds every annotation of an image: from the top, from the
    side), and ``baseline_trials`` trials of the ``baseline`` method whose successes are stored
    (experience the robot collected itself, as in incremental learning: grasps known to hold in
    this simulator). With ``verify``, an annotated grasp is stored only when the robot, executing
    it on that very view, holds the object (the database keeps successful grasps only, as the
    paper's does). Resumable: what is stored already (by its source tag) is skipped.
    """
    db = open_or_create_database(directory, model, model_path)
    done = {g.source for g in db.groups()}
    for index, obj in enumerate(tqdm(objects, desc="experience", unit="object")):
        scene = None
        for k in range(views_per_object):
            tag = f"annotation:{obj.object_id}:{k}"
            if any(source.startswith(tag + ":") for source in done):
                continue
            scene = scene or Scene(obj)
            view_seed = seed + 1000 * k + 17
            try:
                observation = observe_on_table(scene, view_seed)
            except SegmentationError:
                continue
            for a, (T_cam, width) in enumerate(annotations_in_camera(scene, kinds)):
                if verify and not annotation_holds(scene, view_seed, T_cam, width):
                    continue
                view = AnnotatedView(observation, T_cam, width, obj.object_id, obj.class_name)
                store_view(db, model, view, f"{tag}:{a}")
        method = make_method(baseline)
        for k in range(baseline_trials):
            trial_id = f"prior:{obj.object_id}:{k}"
            if f"trial:{trial_id}" in done:  # a failed one runs again (same seed, stores nothing)
                continue
            scene = scene or Scene(obj)
            run_trial(
                scene,
                method,
                trial_id,
                k,
                seed + 7 * index + 31 * k + 5,
                on_success=success_recorder(db, model, obj, trial_id),
            )
        if scene is not None:
            scene.close()
    return db


def annotation_holds(scene: Scene, view_seed: int, T_cam_grasp: np.ndarray, width: float) -> bool:
    """Execute an annotated grasp on the view it annotates (``scene`` reset with ``view_seed``,
    as observed) and report whether the object was held; the scene is left reset again."""
    scene.reset(view_seed)
    T_world = scene.T_world_camera() @ T_cam_grasp
    held = (
        check_grasp(scene, T_world, width) is None and execute_grasp(scene, T_world, width).success
    )
    scene.reset(view_seed)
    return held


def prior_experience(config: ml_collections.ConfigDict, model, model_path: str, out: Path):
    """The protocol's experience database in ``out/experiences`` (built once, then reused)."""
    objects = protocol_objects(config.objects, config.experience_instances, config.library_seed)
    return build_experience_database(
        Path(out) / "experiences",
        model,
        Path(model_path),
        objects,
        config.experience_views,
        config.seed,
        tuple(k for k in config.experience_grasps.split(",") if k),
        config.experience_trials,
        config.experience_baseline,
        config.verify_annotations,
    )


# ------------------------------------------------------------------------------------ trials


def trial_seed(config: ml_collections.ConfigDict, object_index: int, pose: int) -> int:
    """The seed of a trial: the same for every method (same pose, same noise)."""
    return int(config.seed) * 1_000_003 + 1009 * object_index + pose


def load_model_and_store(config, method: str, model_path: str | None, out: Path):
    """(model, experience database) for methods that need them, else (None, None)."""
    if method not in ("dgcm", "fused"):
        return None, None
    from dgcmjax.inference import load_model

    if model_path is None:
        raise ValueError(f"method {method!r} needs --model (e.g. models/small.npz)")
    model = load_model(model_path)
    return model, prior_experience(config, model, model_path, out)


def run_trials(
    config: ml_collections.ConfigDict,
    method_name: str,
    out: Path,
    model_path: str | None = None,
    objects: str | None = None,
    video: Path | None = None,
) -> dict:
    """The trial protocol for one method; returns the JSON summary (see evaluate.py)."""
    out = Path(out)
    spec = objects or config.objects
    targets = protocol_objects(spec, config.target_instances, config.library_seed)
    model, store = load_model_and_store(config, method_name, model_path, out)
    method = make_method(method_name, model, store)
    log = RecordLog(out / f"trials-{method_name}.jsonl")
    frames: list[np.ndarray] = []
    started, ran = time.perf_counter(), 0
    total = len(targets) * config.poses_per_object
    bar = tqdm(total=total, desc=f"trials ({method_name})", unit="trial")
    for index, obj in enumerate(targets):
        pending = [
            p for p in range(config.poses_per_object) if f"{obj.object_id}/{p}" not in log.records
        ]
        bar.update(config.poses_per_object - len(pending))
        if not pending:
            continue
        scene = Scene(obj)
        for pose in pending:
            observer = None
            if video is not None and not frames:

                def observer(phase: str, scene=scene) -> None:
                    frames.append(scene.render_external(480, 360))

            record = run_trial(
                scene,
                method,
                f"{obj.object_id}/{pose}",
                pose,
                trial_seed(config, index, pose),
                noise=config.depth_noise,
                max_candidates=config.max_candidates,
                observer=observer,
            )
            log.append(record)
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
    summary = {
        "method": method_name,
        **table,
        "trials_per_min": 60.0 * ran / elapsed if ran else None,
        "stage_seconds": stage_medians(records),
        "records": str(log.path),
    }
    if video is not None and frames:
        write_gif(frames, video)
        summary["video"] = str(video)
    return summary


def stage_medians(records: Sequence[dict]) -> dict[str, float]:
    """Median seconds per trial stage."""
    stages: dict[str, list[float]] = defaultdict(list)
    for r in records:
        for name, seconds in r.get("seconds", {}).items():
            stages[name].append(seconds)
    return {name: round(float(np.median(v)), 3) for name, v in stages.items()}


def write_gif(frames: Sequence[np.ndarray], path: Path, fps: float = 10.0) -> None:
    """An animated GIF of (H, W, 3) uint8 frames, written atomically."""
    import io

    from PIL import Image

    from render.manifest import atomic_write_bytes

    images = [Image.fromarray(f) for f in frames]
    buf = io.BytesIO()
    images[0].save(
        buf,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=int(1000 / fps),
        loop=0,
    )
    atomic_write_bytes(Path(path), buf.getvalue())


# ------------------------------------------------------------------------------------ incremental


def success_recorder(db, model, obj: ObjectModel, trial_id: str):
    """A ``run_trial`` ``on_success`` callback that stores the successful grasp as experience."""

    def remember(observation: Observation, T_cam_grasp: np.ndarray, width: float) -> None:
        view = AnnotatedView(observation, T_cam_grasp, width, obj.object_id, obj.class_name)
        store_view(db, model, view, source=f"trial:{trial_id}")

    return remember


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


def run_incremental(config: ml_collections.ConfigDict, model_path: str, out: Path) -> dict:
    """The incremental experiment (see the module docstring); returns the JSON summary."""
    from dgcmjax.inference import load_model
    from robot.methods import DgcmMethod, IncrementalMethod

    out = Path(out)
    model = load_model(model_path)
    base = prior_experience(config, model, model_path, out)
    snapshot = base.export(out / "incremental" / "prior.sqlite")
    base.close()
    summary: dict = {"switch_distance": config.switch_distance, "objects": {}}
    targets = protocol_objects(
        config.incremental_objects, config.incremental_instances, config.library_seed
    )
    for index, obj in enumerate(targets):
        directory = out / "incremental" / obj.object_id
        log = RecordLog(directory / "attempts.jsonl")
        db = open_or_create_database(directory / "experiences", model, Path(model_path))
        if len(db) == 0:
            db.import_file(snapshot)
        baseline = make_method(config.incremental_baseline)
        method = IncrementalMethod(DgcmMethod(model, db), baseline, config.switch_distance)

        scene = Scene(obj)
        successes: list[bool] = []
        progress = tqdm(desc=obj.object_id, unit="try", total=config.incremental_attempts)
        while len(successes) < (needed := attempts_needed(successes, config.incremental_attempts)):
            progress.total = needed
            attempt = len(successes)
            trial_id = f"{obj.object_id}/{attempt}"
            if trial_id in log.records:
                successes.append(bool(log.records[trial_id]["success"]))
                progress.update()
                continue
            seed = trial_seed(config, 500 + index, attempt)
            record = run_trial(
                scene,
                method,
                trial_id,
                attempt,
                seed,
                noise=config.depth_noise,
                max_candidates=config.max_candidates,
                on_success=success_recorder(db, model, obj, trial_id),
            )
            log.append(record)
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
            "failures": dict(Counter(r["reason"] for r in rows if not r["success"])),
        }
    rates = [o["rate_after_second_success"] for o in summary["objects"].values()]
    known = [r for r in rates if r is not None]
    summary["mean_rate_after_second_success"] = float(np.mean(known)) if known else None
    plot_incremental(summary, out / "incremental.png")
    summary["plot"] = str(out / "incremental.png")
    return summary


def plot_incremental(summary: dict, path: Path) -> None:
    """Success (markers) and nearest feature distance (line) over attempts, one panel an object."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    objects = summary["objects"]
    fig, axes = plt.subplots(len(objects), 1, figsize=(7, 2.4 * len(objects)), squeeze=False)
    for ax, (name, o) in zip(axes[:, 0], objects.items(), strict=True):
        attempts = np.arange(1, len(o["success"]) + 1)
        distance = [np.nan if d is None else d for d in o["nearest_distance"]]
        ax.plot(attempts, distance, "-o", color="tab:blue", label="nearest feature distance")
        ax.axhline(summary["switch_distance"], color="tab:blue", ls=":", lw=1)
        ax.set_ylabel("distance")
        ax.set_title(f"{name}: success (green) / failure (red); proposer letter")
        twin = ax.twinx()
        colours = ["tab:green" if s else "tab:red" for s in o["success"]]
        twin.scatter(attempts, o["success"], c=colours, marker="s", zorder=3)
        for a, s, p in zip(attempts, o["success"], o["proposer"], strict=True):
            twin.annotate(
                (p or "-")[0], (a, s), textcoords="offset points", xytext=(0, 6), ha="center"
            )
        twin.set_ylim(-0.3, 1.4)
        twin.set_yticks([0, 1], ["fail", "success"])
        ax.set_xlabel("attempt")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


# ------------------------------------------------------------------------------------ offline


def table_views(objects: Sequence[ObjectModel], views: int, seed: int, kind: str = "top"):
    """``views`` annotated head-camera views of each object on the table (``dgcmjax.offline``
    View rows, one list per object), segmented as trial inputs are. Views whose segmentation
    fails are replaced by new poses."""
    from dgcmjax.offline import View

    per_object = []
    for k, obj in enumerate(tqdm(objects, desc="views", unit="object")):
        scene, rows, attempt = Scene(obj), [], 0
        while len(rows) < views and attempt < 3 * views:
            try:
                v = annotated_view(scene, seed + 7919 * k + attempt, kind)
            except SegmentationError:
                attempt += 1
                continue
            attempt += 1
            obs = v.observation
            rows.append(
                View(
                    v.object_id,
                    v.class_name,
                    obs.depth,
                    obs.segmentation.mask,
                    v.T_cam_grasp,
                    v.width,
                )
            )
        scene.close()
        per_object.append(rows)
    return per_object


def run_offline(
    config: ml_collections.ConfigDict,
    model_path: str,
    out: Path,
    max_experiences: int = 5,
    views: int = 10,
) -> dict:
    """Accuracy against experiences per instance, class-specific and all-class (Figure 7 left),
    and the instance-to-instance transfer matrix with one experience (Figure 7 right)."""
    from dgcmjax.inference import load_model
    from dgcmjax.offline import evaluate, transfer_matrix

    model = load_model(model_path)
    objects = protocol_objects(config.offline_objects, config.target_instances, config.library_seed)
    per_object = table_views(objects, views, config.seed)
    curves: dict[str, dict[str, list]] = {}
    for database in ("same-class", "all"):
        curves[database] = {}
        for n in range(1, max_experiences + 1):
            accuracy, _ = evaluate(model, per_object, n, database)
            for name, value in accuracy.items():
                curves[database].setdefault(name, []).append(value)
    ids, matrix = transfer_matrix(model, per_object, 1)
    summary = {
        "experiences_per_instance": list(range(1, max_experiences + 1)),
        "accuracy": curves,
        "transfer_matrix": {"objects": ids, "accuracy": matrix.tolist()},
        "views_per_instance": views,
    }
    plot_offline(summary, Path(out) / "offline.png")
    summary["plot"] = str(Path(out) / "offline.png")
    return summary


def plot_offline(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 5))
    x = summary["experiences_per_instance"]
    for database, style in (("same-class", "--"), ("all", "-")):
        for name, values in summary["accuracy"][database].items():
            left.plot(x, values, style, marker="o", label=f"{name} ({database})")
    left.set_xlabel("experiences per instance")
    left.set_ylabel("accuracy (< 5 cm, < 15 deg)")
    left.set_ylim(0, 1.05)
    left.legend(fontsize=7, ncol=2)
    ids = summary["transfer_matrix"]["objects"]
    matrix = np.asarray(summary["transfer_matrix"]["accuracy"])
    image = right.imshow(matrix, vmin=0, vmax=1, cmap="viridis")
    right.set_xticks(range(len(ids)), ids, rotation=90, fontsize=7)
    right.set_yticks(range(len(ids)), ids, fontsize=7)
    right.set_xlabel("query instance")
    right.set_ylabel("experience instance")
    fig.colorbar(image, ax=right)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def handle_visible(view, crop_size: int) -> bool:
    """Whether enough of the handle's grasp region is in view to match it (a view whose handle
    is turned away cannot show DGCM-Net where the handle is)."""
    from dgcmjax.transfer import MIN_ROI_POINTS, roi_mask
    from render.preprocess import preprocess

    crop = preprocess(view.depth, view.mask, HSR_HEAD.K, size=crop_size)
    return (
        int(roi_mask(crop.points, crop.mask, view.T_cam_grasp, view.width).sum()) >= MIN_ROI_POINTS
    )


def run_semantic(
    config: ml_collections.ConfigDict, model_path: str, views: int = 12, experiences: int = 2
) -> dict:
    """Handle grasps of mugs as the only experiences: how often DGCM-Net's best grasp on an
    unseen mug lands on its handle: ``on_handle_position``, its centre within 3 cm of the handle
    annotation's; ``on_handle``, its approach also within 15 degrees of the annotation's. Views
    whose handle is turned away from the camera are left out (counted)."""
    from dgcmjax.inference import load_model
    from dgcmjax.offline import evaluate

    model = load_model(model_path)
    mugs = protocol_objects("mug", config.target_instances, config.library_seed)
    per_object = table_views(mugs, views, config.seed, kind="handle")
    S = model.config.crop_size
    visible = [[v for v in rows if handle_visible(v, S)] for rows in per_object]
    hidden = sum(len(a) - len(b) for a, b in zip(per_object, visible, strict=True))
    accuracy, records = evaluate(model, visible, experiences, "other-instances")
    near = [r["translation_error_m"] < 0.03 for r in records]
    on_handle = [n and r["rotation_error_deg"] < 15 for n, r in zip(near, records, strict=True)]
    return {
        "on_handle": float(np.mean(on_handle)) if on_handle else None,
        "on_handle_position": float(np.mean(near)) if near else None,
        "metric_vs_handle_grasp": accuracy["overall"],
        "queries": len(records),
        "views_with_handle_hidden": hidden,
        "experiences_per_mug": experiences,
    }
