"""Semantic grasping: with handle grasps of mugs as the only experiences, how often DGCM-Net's
best grasp on an unseen mug lands on its handle."""

from __future__ import annotations

import dataclasses

import ml_collections
import numpy as np

from render.camera import HSR_HEAD
from robot.experiments.offline import table_views
from robot.experiments.records import protocol_objects, transfer_settings


def handle_visible(view, crop_size: int) -> bool:
    """Whether enough of the handle's grasp region is in view to match it (a view whose handle
    is turned away cannot show DGCM-Net where the handle is)."""
    from dgcmjax.experience.transfer import MIN_ROI_POINTS, roi_mask
    from render.preprocess import preprocess

    crop = preprocess(view.depth, view.mask, HSR_HEAD.K, size=crop_size)
    return (
        int(roi_mask(crop.points, crop.mask, view.T_cam_grasp, view.width).sum()) >= MIN_ROI_POINTS
    )


def handle_views(
    mug, seed: int, needed: int, config: ml_collections.ConfigDict, crop_size: int
) -> tuple[list, int]:
    """(the first ``needed`` or more handle-visible views of ``mug``, how many views were taken):
    ``config.semantic_views_per_mug`` views, doubled until enough show the handle or
    ``config.semantic_max_views_per_mug`` is reached (the sensor model loses most handles).

    Raises:
        ValueError: fewer than ``needed`` handle-visible views at the most views allowed.
    """
    views = config.semantic_views_per_mug
    while True:
        rows = table_views([mug], views, seed, "handle", config.depth_noise, config.keep_bottom)[0]
        visible = [v for v in rows if handle_visible(v, crop_size)]
        if len(visible) >= needed:
            return visible, len(rows)
        if views >= config.semantic_max_views_per_mug:
            raise ValueError(
                f"{mug.object_id} shows its handle in {len(visible)} of {len(rows)} views, "
                f"fewer than the {needed} experiences + queries asked for: raise "
                "--config.semantic_max_views_per_mug or lower --config.semantic_queries_per_mug"
            )
        views = min(2 * views, config.semantic_max_views_per_mug)


def run_semantic(config: ml_collections.ConfigDict, model_path: str) -> dict:
    """Handle grasps of mugs as the only experiences: how often DGCM-Net's best grasp on an
    unseen mug lands on its handle: ``on_handle_position``, its centre within 3 cm of the handle
    annotation's; ``on_handle``, its approach also within 15 degrees of the annotation's.

    Each mug of ``config.target_instances`` is viewed until it has shown its handle
    (:func:`handle_views`; views whose handle is turned away are left out, counted) in
    ``config.semantic_experiences_per_mug`` views, its experiences, plus
    ``config.semantic_queries_per_mug``, its queries, matched against the other mugs' experiences
    (each stored mirrored as well with ``config.semantic_mirror_experiences``).

    Raises:
        ValueError: a mug shows its handle in too few views (the message says what to change).
    """
    from dgcmjax.experience.offline import evaluate
    from dgcmjax.network.loading import load_model

    n, queries = config.semantic_experiences_per_mug, config.semantic_queries_per_mug
    model = load_model(model_path)
    mugs = protocol_objects("mug", config.target_instances, config.library_seed)
    S = model.config.crop_size
    found = [
        handle_views(m, config.seed + 7919 * k, n + queries, config, S) for k, m in enumerate(mugs)
    ]
    visible = [rows for rows, _ in found]
    hidden = sum(taken - len(rows) for rows, taken in found)
    unused = sum(len(rows) - n - queries for rows in visible)
    used = [rows[: n + queries] for rows in visible]
    settings = transfer_settings(config)
    mirror = bool(config.semantic_mirror_experiences)
    accuracy, records = evaluate(model, used, n, "other-instances", settings, mirror)
    near = [r["translation_error_m"] < 0.03 for r in records]
    on_handle = [a and r["rotation_error_deg"] < 15 for a, r in zip(near, records, strict=True)]
    return {
        "on_handle": float(np.mean(on_handle)),
        "on_handle_position": float(np.mean(near)),
        "on_handle_hits": int(sum(on_handle)),
        "on_handle_position_hits": int(sum(near)),
        "metric_vs_handle_grasp": accuracy["overall"],
        "queries": len(records),
        "views_with_handle_hidden": hidden,
        "views_with_handle_visible_unused": unused,
        "experiences_per_mug": n,
        "mirrored_experiences": mirror,
        "transfer": dataclasses.asdict(settings),
        "views_per_mug": [taken for _, taken in found],
        "depth_noise": bool(config.depth_noise),
        "keep_bottom": bool(config.keep_bottom),
    }
