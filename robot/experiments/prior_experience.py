"""The robot's prior experience: annotated head-camera views of objects that are not trial
targets (segmented exactly as trial inputs are), stored in an experience database with the
successes of baseline trials (:func:`build_experience_database`); the model and database of the
methods that need them (:func:`load_model_and_store`).

Frames: world (MuJoCo, z up, metres), head camera (OpenCV).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import ml_collections
import numpy as np
from tqdm import tqdm

from dgcmjax.experience.offline import annotation_grasp
from render.objects import ObjectModel
from robot.execution import check_grasp, execute_grasp
from robot.experiments.records import (
    PRIOR_FIELDS,
    keep_settings,
    protocol_objects,
    run_settings,
    settings_path,
)
from robot.methods import MODEL_METHODS, make_method
from robot.observation import Observation
from robot.scene import Scene
from robot.segmentation import SegmentationError, segment_object
from robot.trial import observe, run_trial


@dataclass
class AnnotatedView:
    """A head-camera view of an object on the table with an annotated grasp (camera frame)."""

    observation: Observation
    T_cam_grasp: np.ndarray
    width: float
    object_id: str
    class_name: str


def observe_on_table(
    scene: Scene, seed: int, noise: bool = False, keep_bottom: bool = False
) -> Observation:
    """Reset ``scene`` with ``seed``, look with the head camera (through the sensor model with
    ``noise``, its randomness from ``seed`` as a trial's) and segment the object (keeping its
    bottom with ``keep_bottom``, as a trial does).

    Raises:
        SegmentationError: the object could not be segmented.
    """
    scene.reset(seed)
    depth = observe(scene, seed if noise else None)
    segmentation = segment_object(depth, scene.K, rng_seed=seed, keep_bottom=keep_bottom)
    return Observation(depth, scene.K, segmentation)


def camera_from_object(scene: Scene) -> np.ndarray:
    """(4, 4) ``T_cam_obj``: the object where it rests now, in the head camera's frame."""
    return np.linalg.inv(scene.T_world_camera()) @ scene.object_pose()


def annotations_in_camera(scene: Scene, kinds: Sequence[str]) -> list[tuple[np.ndarray, float]]:
    """(T_cam_grasp, width) of every annotated grasp of the object of one of ``kinds``, where
    the object rests now."""
    T_cam_obj = camera_from_object(scene)
    return [(T_cam_obj @ g.T_obj_grasp, g.width) for g in scene.obj.grasps if g.kind in kinds]


def annotated_view(
    scene: Scene, seed: int, kind: str = "top", noise: bool = False, keep_bottom: bool = False
) -> AnnotatedView:
    """A view of the object on the table with its canonical (first) grasp of ``kind`` (through
    the sensor model with ``noise``; the segmentation keeping the bottom with ``keep_bottom``).

    Raises:
        SegmentationError: the object could not be segmented.
    """
    observation = observe_on_table(scene, seed, noise, keep_bottom)
    grasp = annotation_grasp(scene.obj, kind)
    T_cam = camera_from_object(scene) @ grasp.T_obj_grasp
    return AnnotatedView(observation, T_cam, grasp.width, scene.obj.object_id, scene.obj.class_name)


def store_view(
    db, model, view: AnnotatedView, source: str, outcome: str = "succeeded"
) -> list[int]:
    """Add an annotated (or successful, or with ``outcome`` "failed" a failed) view to an
    experience database with its duplicates;
    its ids, or none when the view as seen has fewer object pixels between the fingers than a
    transfer needs (:data:`dgcmjax.experience.transfer.MIN_ROI_POINTS`, the bound
    ``dgcmjax.commands.remember`` refuses below): such a grasp could never be proposed."""
    from dgcmjax.experience.record import group_from_image
    from dgcmjax.experience.transfer import MIN_ROI_POINTS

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
    for row in rows:
        row.outcome = outcome
    if int(rows[0].roi.sum()) < MIN_ROI_POINTS:
        return []
    return db.add_group(rows)


def open_or_create_database(directory: Path, model, model_path: Path):
    """The experience database in ``directory`` for ``model`` (created when absent)."""
    from dgcmjax.experience.database import ExperienceDB
    from dgcmjax.network.loading import model_fingerprint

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
    noise: bool = False,
    keep_bottom: bool = False,
):
    """The prior experience of a trial protocol, from objects that are never trial targets.

    Each object gives ``views_per_object`` head-camera views, stored once per annotated grasp of
    ``kinds`` (the paper's database holds every annotation of an image: from the top, from the
    side), and ``baseline_trials`` trials of the ``baseline`` method whose successes are stored
    (experience the robot collected itself, as in incremental learning: grasps known to hold in
    this simulator). With ``verify``, an annotated grasp is stored only when the robot, executing
    it on that very view, holds the object (the database keeps successful grasps only, as the
    paper's does). With ``noise`` every view and trial sees through the sensor model, seeded by
    its own seed, and with ``keep_bottom`` every segmentation keeps the object's bottom
    (``robot/footprint.py``). Resumable: what is stored already (by its source tag) is skipped.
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
                observation = observe_on_table(scene, view_seed, noise, keep_bottom)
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
                noise=noise,
                keep_bottom=keep_bottom,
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
    """The protocol's experience database in ``out/experiences`` (built once, then reused; only
    with the config's :data:`PRIOR_FIELDS` it was started with, which ``keep_settings`` checks)."""
    objects = protocol_objects(config.objects, config.experience_instances, config.library_seed)
    directory = Path(out) / "experiences"
    settings = run_settings(config, PRIOR_FIELDS)
    keep_settings(settings_path(directory), settings, directory, directory.exists())
    return build_experience_database(
        directory,
        model,
        Path(model_path),
        objects,
        config.experience_views,
        config.seed,
        tuple(k for k in config.experience_grasps.split(",") if k),
        config.experience_trials,
        config.experience_baseline,
        config.verify_annotations,
        config.depth_noise,
        config.keep_bottom,
    )


def success_recorder(db, model, obj: ObjectModel, trial_id: str):
    """A ``run_trial`` ``on_success`` callback that stores the successful grasp as experience."""

    def remember(observation: Observation, T_cam_grasp: np.ndarray, width: float) -> None:
        view = AnnotatedView(observation, T_cam_grasp, width, obj.object_id, obj.class_name)
        store_view(db, model, view, source=f"trial:{trial_id}")

    return remember


def failure_recorder(db, model, obj: ObjectModel, trial_id: str):
    """A callback ``(observation, T_cam_grasp, width) -> stored`` that stores a failed attempt's
    executed grasp (camera frame of the observation, metres) as a negative experience (not when
    too few object pixels lie between its fingers for a transfer, as :func:`store_view`)."""

    def remember(observation: Observation, T_cam_grasp: np.ndarray, width: float) -> bool:
        view = AnnotatedView(observation, T_cam_grasp, width, obj.object_id, obj.class_name)
        return bool(store_view(db, model, view, source=f"trial:{trial_id}", outcome="failed"))

    return remember


def load_model_and_store(config, method: str, model_path: str | None, out: Path):
    """(model, experience database) for methods that need them, else (None, None)."""
    if method not in MODEL_METHODS:
        return None, None
    from dgcmjax.network.loading import load_model

    if model_path is None:
        raise ValueError(f"method {method!r} needs --model (the bundled model is the default)")
    model = load_model(model_path)
    return model, prior_experience(config, model, model_path, out)
