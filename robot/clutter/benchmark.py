"""The clutter-removal benchmark of one method (``evaluate.py clutter``): ``config.scenes`` scenes
of each kind (``config.kinds``: pile, packed), ``config.objects_per_scene`` objects each drawn
from the held-out instances (``config.objects`` at ``config.target_instances``) or the user's
meshes; the same objects, layouts and seeds for every method. Episode records are appended to
``OUT/clutter-<method>-<segmentation>.jsonl`` as scenes finish (a rerun resumes; only under the
settings it was started with); the summary holds GSR and DR per kind, and for DGCM-Net's methods
the nearest feature distance in clutter against the same objects alone on the table.

With ``config.learn_from_failures`` (DGCM-Net's methods) every failed attempt whose grasp was
executed is stored as a negative experience in the run's own copy of the prior experience
(``OUT/<stem>-experiences``; the prior stays as it was), and every later proposal, in that scene
and the next ones, tries the candidates that repeat a stored failure last
(:class:`robot.failure_aware.FailureAware`).
"""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

import ml_collections
import numpy as np
from tqdm import tqdm

from dgcmjax.experience.failures import FailureMemory
from render.objects import ObjectModel
from robot.clutter.episode import Attempt, EpisodeRecord, run_episode
from robot.clutter.layout import KINDS, lay_out
from robot.clutter.metrics import clutter_table, occlusion_table
from robot.clutter.perception import SEGMENTATIONS
from robot.clutter.scene import ClutterScene
from robot.experiments.prior_experience import (
    failure_recorder,
    load_model_and_store,
    observe_on_table,
    open_or_create_database,
)
from robot.experiments.records import (
    ATTEMPT_FIELDS,
    RecordLog,
    forget_unrecorded,
    protocol_objects,
    run_settings,
    transfer_settings,
)
from robot.experiments.video import write_gif
from robot.failure_aware import FailureAware
from robot.methods import MODEL_METHODS, make_method
from robot.scene import Scene
from robot.segmentation import SegmentationError

#: The config fields an episode's outcome depends on, given its scene index and kind.
CLUTTER_FIELDS = (
    "objects",
    *ATTEMPT_FIELDS,
    "objects_per_scene",
    "area",
    "max_failures",
    "extra_attempts",
    "segmentation",
    "learn_from_failures",
)


def check_config(config: ml_collections.ConfigDict) -> list[str]:
    """The config's scene kinds; ValueError naming the field for a bad value."""
    kinds = [k.strip() for k in str(config.kinds).split(",") if k.strip()]
    if not kinds or any(k not in KINDS for k in kinds):
        raise ValueError(
            f"--config.kinds={config.kinds!r}: give scene kinds among {', '.join(KINDS)}"
        )
    if config.segmentation not in SEGMENTATIONS:
        raise ValueError(
            f"--config.segmentation={config.segmentation!r}: choose one of "
            f"{', '.join(SEGMENTATIONS)}"
        )
    for name in ("objects_per_scene", "scenes", "max_failures"):
        if int(config[name]) < 1:
            raise ValueError(f"--config.{name}={config[name]}: must be at least 1")
    if len(config.area) != 2 or min(config.area) <= 0:
        raise ValueError(f"--config.area={config.area}: give two positive side lengths (m)")
    return kinds


def failure_keeper(method: FailureAware, db, model, scene: ClutterScene, trial_id: str):
    """An ``after_attempt`` callback of :func:`run_episode`: it notes how many candidates of the
    cluster grasped repeated a stored failure, and stores a failed attempt's executed grasp as a
    negative experience of the object it aimed at (the ground truth names the record only)."""

    def keep(attempt: Attempt) -> None:
        attempt.demoted, method.last_rejected = method.last_rejected, 0  # 0 if it proposed none
        if attempt.target is None:
            return
        obj = next(o for o in scene.objects if o.object_id == attempt.target)
        recorder = failure_recorder(db, model, obj, f"{trial_id}/{attempt.index}")
        attempt.failure_stored = method.remember_failure(attempt, recorder)

    return keep


def scene_objects(pool: list[ObjectModel], count: int, seed: int, index: int) -> list[ObjectModel]:
    """The ``count`` distinct objects of scene ``index`` drawn from ``pool`` (the same for every
    method and both kinds).

    Raises:
        ValueError: the pool holds fewer than ``count`` objects.
    """
    if len(pool) < count:
        raise ValueError(
            f"a scene needs {count} objects, the objects give {len(pool)}: pass more "
            "(--objects, --config.target_instances) or lower --config.objects_per_scene"
        )
    rng = np.random.default_rng([int(seed), int(index), 0x0B])
    return [pool[i] for i in rng.choice(len(pool), size=count, replace=False)]


def scene_seed(config: ml_collections.ConfigDict, index: int) -> int:
    """The seed of scene ``index`` (its layout and every attempt's noise and proposals)."""
    return int(config.seed) * 1_000_003 + 7 * int(index) + 3


def file_slug(name: str) -> str:
    """A method's name as a file name part (a user's ``PATH.py:FUNCTION`` keeps its letters)."""
    return re.sub(r"[^A-Za-z0-9_.,-]+", "_", name)


def isolated_distances(
    config: ml_collections.ConfigDict, method, objects: list[ObjectModel], cache: Path
) -> dict[str, float]:
    """DGCM-Net's nearest feature distance of each object alone on the table (a single-object
    trial's view, seed ``config.seed``), object id -> distance; kept in ``cache`` (JSON) and
    only the missing ones computed."""
    known = json.loads(cache.read_text()) if cache.exists() else {}
    missing = [o for o in objects if o.object_id not in known]
    for obj in tqdm(missing, desc="isolated views", unit="object", disable=not missing):
        with Scene(obj) as scene:
            try:
                observation = observe_on_table(scene, int(config.seed), config.depth_noise)
            except SegmentationError:
                continue
            distance = method.propose(observation, np.random.default_rng(0)).nearest_distance
        if np.isfinite(distance):
            known[obj.object_id] = float(distance)
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_text(json.dumps(known, indent=1))
    return known


def learning_copy(store, model, model_path: str, directory: Path):
    """The run's experience database in ``directory``: the prior ``store``'s rows copied in once,
    then the failures the run stores (a resumed run finds them there)."""
    db = open_or_create_database(directory, model, Path(model_path))
    if len(db) == 0:
        snapshot = store.export(directory.with_name(directory.name + "-prior.sqlite"))
        db.import_file(snapshot)
        snapshot.unlink()
    return db


def run_clutter(
    config: ml_collections.ConfigDict,
    method_name: str,
    out: Path,
    model_path: str | None = None,
    objects: str | None = None,
    video: Path | None = None,
) -> dict:
    """The clutter benchmark of one method (module docstring); returns the JSON summary:
    ``{"method", "segmentation", KIND: clutter_table, ..., "occlusion" (dgcm, fused),
    "scenes_per_min", "records", "video"}``."""
    from dgcmjax.network.loading import model_fingerprint

    kinds = check_config(config)
    out = Path(out)
    pool = protocol_objects(objects or config.objects, config.target_instances, config.library_seed)
    layouts = [
        scene_objects(pool, int(config.objects_per_scene), int(config.seed), i)
        for i in range(int(config.scenes))
    ]
    uses_model = method_name in MODEL_METHODS and model_path and Path(model_path).is_file()
    settings = run_settings(
        config,
        CLUTTER_FIELDS,
        pool=[o.object_id for o in pool],
        model=model_fingerprint(model_path) if uses_model else None,
    )
    learn = bool(config.learn_from_failures)
    if learn and method_name not in MODEL_METHODS:
        raise ValueError(
            f"--config.learn_from_failures=True carries failures with DGCM-Net: use it with "
            f"--method {' or '.join(MODEL_METHODS)}, not {method_name!r}"
        )
    stem = f"clutter-{file_slug(method_name)}-{config.segmentation}"
    stem += "-failures" if learn else ""
    log = RecordLog(out / f"{stem}.jsonl", settings)  # before any work
    model, store = load_model_and_store(config, method_name, model_path, out)
    if learn:
        prior, store = store, learning_copy(store, model, model_path, out / f"{stem}-experiences")
        prior.close()
        # failures stored by a scene killed before its record: it runs again from its start
        forget_unrecorded(store, log, tuple(f"{kind}/" for kind in KINDS))
        memory = FailureMemory(model, store, settings=transfer_settings(config))
    method = make_method(method_name, model, store, transfer_settings(config))
    frames: list[np.ndarray] = []
    started, ran = time.perf_counter(), 0
    bar = tqdm(total=len(kinds) * len(layouts), desc=f"clutter ({method_name})", unit="scene")
    for kind in kinds:
        for index, chosen in enumerate(layouts):
            trial_id = f"{kind}/{index}"
            if trial_id in log.records:
                bar.update(1)
                continue
            film = video is not None and not frames
            with ClutterScene(chosen, kind, tuple(config.area), arrange=lay_out) as scene:
                calls = iter(range(1 << 62))
                acting, after_attempt = method, None
                if learn:
                    acting = FailureAware(method, memory, camera_pose=scene.T_world_camera)
                    after_attempt = failure_keeper(acting, store, model, scene, trial_id)

                def observer(phase: str, scene=scene, film=film, calls=calls) -> None:
                    # every third observation: 10 frames a simulated second
                    if next(calls) % 3 == 0 and film:
                        frames.append(scene.render_external(480, 360))

                record = EpisodeRecord(
                    trial_id,
                    method_name,
                    kind,
                    index,
                    scene_seed(config, index),
                    config.segmentation,
                    [o.object_id for o in chosen],
                    [o.class_name for o in chosen],
                )
                run_episode(
                    scene,
                    acting,
                    record,
                    noise=config.depth_noise,
                    max_candidates=config.max_candidates,
                    max_failures=config.max_failures,
                    extra_attempts=config.extra_attempts,
                    keep_bottom=config.keep_bottom,
                    observer=observer,
                    after_attempt=after_attempt,
                )
            log.append(record)
            ran += 1
            bar.update(1)
            done = clutter_table(r for r in log.records.values() if r["kind"] == kind)
            bar.set_postfix(kind=kind, gsr=f"{done['gsr']:.2f}", dr=f"{done['dr']:.2f}")
    bar.close()
    records = [log.records[f"{k}/{i}"] for k in kinds for i in range(len(layouts))]
    summary: dict = {
        "method": method_name,
        "segmentation": config.segmentation,
        "learn_from_failures": learn,
    }
    for kind in kinds:
        summary[kind] = clutter_table(r for r in records if r["kind"] == kind)
        if learn:
            made = [a for r in records if r["kind"] == kind for a in r["attempts"]]
            summary[kind]["failures_stored"] = sum(bool(a.get("failure_stored")) for a in made)
            summary[kind]["candidates_demoted"] = sum(a.get("demoted", 0) for a in made)
    if method_name in MODEL_METHODS:
        used = {o.object_id: o for chosen in layouts for o in chosen}
        isolated = isolated_distances(
            config, method, list(used.values()), out / f"isolated-{file_slug(method_name)}.json"
        )
        summary["occlusion"] = occlusion_table(records, isolated)
    if store is not None:
        store.close()
    elapsed = time.perf_counter() - started
    summary["scenes_per_min"] = 60.0 * ran / elapsed if ran else None
    summary["records"] = str(log.path)
    if video is not None and frames:
        write_gif(frames, video)
        summary["video"] = str(video)
    return summary
