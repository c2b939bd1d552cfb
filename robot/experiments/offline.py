"""Offline accuracy on head-camera views of objects on the table (Figure 7): accuracy against
experiences per instance and the instance-to-instance transfer matrix."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import ml_collections
from tqdm import tqdm

from render.objects import ObjectModel
from robot.experiments.plots import plot_offline
from robot.experiments.prior_experience import annotated_view
from robot.experiments.records import protocol_objects, transfer_settings
from robot.scene import Scene
from robot.segmentation import SegmentationError


def table_views(
    objects: Sequence[ObjectModel],
    views: int,
    seed: int,
    kind: str = "top",
    noise: bool = False,
    keep_bottom: bool = False,
):
    """``views`` annotated head-camera views of each object on the table
    (``dgcmjax.experience.offline`` View rows, one list per object), seen (through the sensor
    model with ``noise``) and segmented as trial inputs are (``keep_bottom`` as a trial's). Views
    whose segmentation fails are replaced by new poses."""
    from dgcmjax.experience.offline import View

    per_object = []
    for k, obj in enumerate(tqdm(objects, desc="views", unit="object")):
        scene, rows, attempt = Scene(obj), [], 0
        while len(rows) < views and attempt < 3 * views:
            try:
                v = annotated_view(scene, seed + 7919 * k + attempt, kind, noise, keep_bottom)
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
    from dgcmjax.experience.offline import evaluate, transfer_matrix
    from dgcmjax.network.loading import load_model

    model = load_model(model_path)
    objects = protocol_objects(config.offline_objects, config.target_instances, config.library_seed)
    per_object = table_views(
        objects, views, config.seed, noise=config.depth_noise, keep_bottom=config.keep_bottom
    )
    settings = transfer_settings(config)
    curves: dict[str, dict[str, list]] = {}
    for database in ("same-class", "all"):
        curves[database] = {}
        for n in range(1, max_experiences + 1):
            accuracy, _ = evaluate(model, per_object, n, database, settings)
            for name, value in accuracy.items():
                curves[database].setdefault(name, []).append(value)
    ids, matrix = transfer_matrix(model, per_object, 1, settings)
    summary = {
        "experiences_per_instance": list(range(1, max_experiences + 1)),
        "accuracy": curves,
        "transfer_matrix": {"objects": ids, "accuracy": matrix.tolist()},
        "views_per_instance": views,
        "depth_noise": bool(config.depth_noise),
        "keep_bottom": bool(config.keep_bottom),
    }
    plot_offline(summary, Path(out) / "offline.png")
    summary["plot"] = str(Path(out) / "offline.png")
    return summary
