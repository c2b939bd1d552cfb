"""Offline grasp-transfer accuracy on rendered views (the paper's "Increasing Experience" test).

    python -m dgcmjax.commands.transfer_accuracy [--model M] --json offline.json

Objects: instances of the classes can, mug, cup and bottle that the bundled model never saw in
training (by default instance 5, the one ``configs/data/small.py`` holds out, and instances 6
and 7, which it never rendered). Each instance is rendered from ``views`` random views
(``render.poses.PoseSampler``: the paper's camera distances and view angles, scale 1); the
annotation of every view is the instance's canonical top grasp. For ``n`` experiences per
instance, the first ``n`` views of every instance (with their rotated duplicates) form one
all-class database, and every other view is a query: correct when the best cluster's grasp is
within 5 cm and 15 degrees (about the gripper's x and y) of the annotation. A second pass leaves
each query's own instance out of the database (``other-instances``: every grasp then comes
from another instance of the class or from another class).
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from dgcmjax.experience.clustering import grasp_error
from dgcmjax.experience.proposer import GraspProposer, MemoryExperiences
from dgcmjax.experience.record import group_from_image
from dgcmjax.experience.transfer import DEFAULT_SETTINGS, TransferSettings
from render.camera import HSR_HEAD
from render.objects import ObjectModel
from render.poses import PoseSampler, pose_from_view
from render.view_scene import ObjectViewRenderer

CLASSES = ("can", "mug", "cup", "bottle")
INSTANCES = (5, 6, 7)
LIBRARY_SEED = 0  # configs/data/paper.py's seed: the instances the bundled model's data used


@dataclass
class View:
    """One rendered view: full-image depth (H, W) metres, mask, and the annotated grasp."""

    object_id: str
    class_name: str
    depth: np.ndarray
    mask: np.ndarray
    T_cam_grasp: np.ndarray
    width: float

    def experience_group(self, model, **labels) -> list:
        """This view and its grasp as one experience group (:func:`group_from_image` with the
        head camera's intrinsics), labelled with its object and class; ``labels`` as there."""
        return group_from_image(
            model,
            self.depth,
            self.mask,
            HSR_HEAD.K,
            self.T_cam_grasp,
            self.width,
            object_id=self.object_id,
            class_name=self.class_name,
            **labels,
        )


def annotation_grasp(obj: ObjectModel, kind: str = "top"):
    """The class's canonical grasp of ``kind``: its first annotation of that kind (for 'top',
    the grasp across the body, not a rim pinch)."""
    for grasp in obj.grasps:
        if grasp.kind == kind:
            return grasp
    raise ValueError(f"{obj.object_id} has no {kind!r} grasp annotation")


class RandomViews:
    """Random head-camera views of objects (``render.poses.PoseSampler``'s distances and view
    angles, scale 1) with their canonical top grasps, drawn from one seeded generator."""

    MIN_PIXELS = 200  # a view showing fewer object pixels is drawn again

    def __init__(self, objects: Sequence[ObjectModel], seed: int) -> None:
        self.objects = list(objects)
        self.renderer = ObjectViewRenderer(self.objects, HSR_HEAD.width, HSR_HEAD.height)
        self.sampler = PoseSampler(HSR_HEAD)
        self.rng = np.random.default_rng(seed)

    def view(self, k: int) -> View:
        """A new random view of object ``k`` (modulo the number of objects)."""
        index = k % len(self.objects)
        obj = self.objects[index]
        grasp = annotation_grasp(obj)
        while True:
            T = pose_from_view(self.sampler.view(self.rng, cylindrical=False), HSR_HEAD.K)
            depth = self.renderer.depth(index, T, np.ones(3), HSR_HEAD.K)
            if np.count_nonzero(depth) >= self.MIN_PIXELS:
                return View(
                    obj.object_id,
                    obj.class_name,
                    depth,
                    depth > 0,
                    T @ grasp.T_obj_grasp,
                    grasp.width,
                )

    def close(self) -> None:
        self.renderer.close()


def render_views(objects: Sequence[ObjectModel], views: int, seed: int) -> list[list[View]]:
    """``views`` views of each object (head-camera intrinsics), per object."""
    source = RandomViews(objects, seed)
    out = [[source.view(k) for _ in range(views)] for k in range(len(objects))]
    source.close()
    return out


def build_store(model, per_object: list[list[View]], n: int, keep=None, mirror: bool = False):
    """An in-memory database of the first ``n`` views of every object for which ``keep(view)``
    holds (all when None); with ``mirror``, each view's mirrored group as well
    (``build_group(..., mirror=True)``, source 'annotation:mirrored')."""
    store = MemoryExperiences()
    for views in per_object:
        for v in views[:n]:
            if keep is not None and not keep(v):
                continue
            store.add_group(v.experience_group(model, keep_image=False))
            if mirror:
                store.add_group(
                    v.experience_group(
                        model, keep_image=False, mirror=True, source="annotation:mirrored"
                    )
                )
    return store


def score_queries(proposer: GraspProposer, views: Sequence[View]) -> list[dict]:
    """One record per query view: whether the best cluster's grasp meets the offline metric."""
    records = []
    for v in views:
        result = proposer.propose(v.depth, v.mask, HSR_HEAD.K)
        best = result.best
        dt, dr = grasp_error(best.T_cam_grasp, v.T_cam_grasp) if best else (np.inf, np.inf)
        nearest = result.experiences[0] if result.experiences else None
        records.append(
            {
                "object_id": v.object_id,
                "class_name": v.class_name,
                "correct": bool(dt < 0.05 and dr < 15.0),
                "translation_error_m": float(dt),
                "rotation_error_deg": float(dr),
                "nearest_object": nearest.object_id if nearest else None,
                "nearest_class": nearest.class_name if nearest else None,
                "nearest_distance": result.nearest_distance,
                "proposals": len(result.proposals),
                "ms": float(sum(result.timings_ms.values())),
            }
        )
    return records


DATABASES = ("all", "other-instances", "same-class")


def _usable_by(database: str, query: View) -> Callable[[View], bool]:
    """Whether an experience view may serve ``query``'s object in ``database`` (not 'all')."""
    if database == "other-instances":
        return lambda v: v.object_id != query.object_id
    return lambda v: v.class_name == query.class_name


def evaluate(
    model,
    per_object: list[list[View]],
    experiences_per_instance: int,
    database: str = "all",
    settings: TransferSettings = DEFAULT_SETTINGS,
    mirror: bool = False,
) -> tuple[dict[str, float], list[dict]]:
    """Accuracy per class (and 'overall') with the first n views of each object as experience.

    ``database``: 'all' (one all-class database), 'other-instances' (a query's own object left
    out, so every grasp comes from another instance: the paper's instance-to-instance transfer),
    'same-class' (only the query's class: the paper's class-specific database). ``mirror``: each
    experience view is stored mirrored as well (:func:`build_store`).
    """
    if database not in DATABASES:
        raise ValueError(f"database must be one of {DATABASES}, got {database!r}")
    n = experiences_per_instance
    shared = build_store(model, per_object, n, mirror=mirror) if database == "all" else None
    records = []
    for views in per_object:
        if database == "all":
            store = shared
        else:
            store = build_store(model, per_object, n, _usable_by(database, views[0]), mirror)
        records += score_queries(GraspProposer(model, store, settings=settings), views[n:])
    by_class: dict[str, list[bool]] = defaultdict(list)
    for r in records:
        by_class[r["class_name"]].append(r["correct"])
    accuracy = {name: float(np.mean(v)) for name, v in sorted(by_class.items())}
    accuracy["overall"] = float(np.mean([r["correct"] for r in records]))
    return accuracy, records


def transfer_matrix(
    model, per_object: list[list[View]], n: int, settings: TransferSettings = DEFAULT_SETTINGS
) -> tuple[list[str], np.ndarray]:
    """(object ids, (M, M) accuracy) with only object a's first ``n`` views as experience
    (row a) for the queries of object b's remaining views (column b)."""
    ids = [views[0].object_id for views in per_object]
    matrix = np.zeros((len(ids), len(ids)))
    for a, source in enumerate(ids):
        store = build_store(model, per_object, n, lambda v, s=source: v.object_id == s)
        proposer = GraspProposer(model, store, settings=settings)
        for b, views in enumerate(per_object):
            records = score_queries(proposer, views[n:])
            matrix[a, b] = np.mean([r["correct"] for r in records]) if records else np.nan
    return ids, matrix
