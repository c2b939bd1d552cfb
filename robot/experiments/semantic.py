"""Semantic grasping: with handle grasps of mugs as the only experiences, how often DGCM-Net's
best grasp on an unseen mug lands on its handle."""

from __future__ import annotations

import ml_collections
import numpy as np

from render.camera import HSR_HEAD
from robot.experiments.offline import table_views
from robot.experiments.records import protocol_objects


def handle_visible(view, crop_size: int) -> bool:
    """Whether enough of the handle's grasp region is in view to match it (a view whose handle
    is turned away cannot show DGCM-Net where the handle is)."""
    from dgcmjax.experience.transfer import MIN_ROI_POINTS, roi_mask
    from render.preprocess import preprocess

    crop = preprocess(view.depth, view.mask, HSR_HEAD.K, size=crop_size)
    return (
        int(roi_mask(crop.points, crop.mask, view.T_cam_grasp, view.width).sum()) >= MIN_ROI_POINTS
    )


def run_semantic(config: ml_collections.ConfigDict, model_path: str) -> dict:
    """Handle grasps of mugs as the only experiences: how often DGCM-Net's best grasp on an
    unseen mug lands on its handle: ``on_handle_position``, its centre within 3 cm of the handle
    annotation's; ``on_handle``, its approach also within 15 degrees of the annotation's.

    Each mug of ``config.target_instances`` is viewed ``config.semantic_views_per_mug`` times;
    views whose handle is turned away from the camera are left out (counted); of the rest, the
    first ``config.semantic_experiences_per_mug`` are its experiences and the next
    ``config.semantic_queries_per_mug`` its queries, matched against the other mugs' experiences.

    Raises:
        ValueError: a mug shows its handle in too few views (the message says how many).
    """
    from dgcmjax.experience.offline import evaluate
    from dgcmjax.network.loading import load_model

    n, queries = config.semantic_experiences_per_mug, config.semantic_queries_per_mug
    model = load_model(model_path)
    mugs = protocol_objects("mug", config.target_instances, config.library_seed)
    per_object = table_views(
        mugs, config.semantic_views_per_mug, config.seed, "handle", config.depth_noise
    )
    S = model.config.crop_size
    visible = [[v for v in rows if handle_visible(v, S)] for rows in per_object]
    for mug, rows in zip(mugs, visible, strict=True):
        if len(rows) < n + queries:
            raise ValueError(
                f"{mug.object_id} shows its handle in {len(rows)} of "
                f"{config.semantic_views_per_mug} views, fewer than the {n} experiences + "
                f"{queries} queries asked for: raise --config.semantic_views_per_mug"
            )
    hidden = sum(len(a) - len(b) for a, b in zip(per_object, visible, strict=True))
    unused = sum(len(rows) - n - queries for rows in visible)
    used = [rows[: n + queries] for rows in visible]
    accuracy, records = evaluate(model, used, n, "other-instances")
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
    }
