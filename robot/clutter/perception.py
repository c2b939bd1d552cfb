"""Every object of a clutter scene segmented, and the order the robot tries them in.

``segmentation='depth'`` (the headline figures): :func:`robot.segmentation.segment_clusters`,
from depth alone; objects that touch, seen from the camera, come as one cluster.
``'simulator'``: the simulator's instance masks of the head camera's view, each object's
pixels above the table found from depth (the same plane and contact band as ``'depth'``), one
segmentation an object; perfect segmentation, for comparison.

The order (:func:`topmost_first`, the same rule for every method): the cluster whose highest
point stands highest above the table first (in a pile the object on top, which nothing holds
down or hides); the next only when none of its candidates is feasible.
"""

from __future__ import annotations

import numpy as np

from robot.clutter.scene import ClutterScene
from robot.segmentation import (
    Segmentation,
    find_table,
    height_above,
    segment_clusters,
    table_defaults,
)

SEGMENTATIONS = ("depth", "simulator")
MIN_OBJECT_POINTS = 50  # pixels an object's segmentation needs (as segment_object's default)


def simulator_segmentations(
    scene: ClutterScene, depth: np.ndarray, rng_seed: int, keep_bottom: bool = False
) -> list[Segmentation]:
    """One :class:`Segmentation` per object with at least ``MIN_OBJECT_POINTS`` pixels above
    the table in the simulator's instance mask of the head camera's view, largest first.

    Raises:
        SegmentationError: the table is not found in ``depth``.
    """
    options = {"rng_seed": rng_seed, "keep_bottom": keep_bottom}
    view = find_table(depth, scene.K, **(table_defaults() | options))
    ids = scene.instance_masks()[view.valid][view.above]
    labels, counts = np.unique(ids[ids >= 0], return_counts=True)
    order = np.argsort(-counts, kind="stable")
    sizes = tuple(int(n) for n in counts[order])
    return [
        view.segmentation(ids == labels[k], sizes) for k in order if counts[k] >= MIN_OBJECT_POINTS
    ]


def segment_scene(
    scene: ClutterScene, depth: np.ndarray, mode: str, rng_seed: int, keep_bottom: bool = False
) -> list[Segmentation]:
    """Every object segmented from (480, 640) ``depth`` in metres, by ``mode`` ('depth' or
    'simulator'; module docstring), largest first; ``keep_bottom`` as ``segment_object``'s.

    Raises:
        ValueError: an unknown mode. SegmentationError: the table is not found.
    """
    if mode == "depth":
        return segment_clusters(depth, scene.K, rng_seed=rng_seed, keep_bottom=keep_bottom)
    if mode == "simulator":
        return simulator_segmentations(scene, depth, rng_seed, keep_bottom)
    raise ValueError(f"unknown segmentation {mode!r}: choose one of {', '.join(SEGMENTATIONS)}")


def topmost_first(segmentations: list[Segmentation]) -> list[Segmentation]:
    """The segmentations ordered by their highest point above the table, highest first."""
    return sorted(segmentations, key=lambda s: -float(np.max(height_above(s.points, s.plane))))
