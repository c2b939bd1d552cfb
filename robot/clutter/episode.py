"""A clutter-removal episode: attempts until the table is clear, 2 failures in a row, or N + 2
attempts (N objects).

An attempt (:func:`attempt_grasp`): the head camera's depth (through the sensor model with
``noise``); every object segmented (``robot/clutter/perception.py``); the clusters in order,
top-most first: the method proposes grasps for a cluster, and its candidates, best first, up to
``max_candidates``, are checked for reach and for collision with the table and **every** object
(``robot.trial.feasible_pose`` on the whole scene); the first feasible one over the clusters in
order is executed (``robot.execution.execute_grasp``). An object lifted and held is removed from
the scene (parked off the table); then the robot returns home and what is left settles; objects
knocked off the table leave the scene too (not removed: they count against DR). An attempt with
no feasible candidate is a failure ('no-proposal', 'unreachable', 'collision'), as a grasp
that misses. Nothing raises out of an episode: an error is a failed attempt, a scene that
cannot be laid out ends as 'error' with no attempt.
"""

from __future__ import annotations

import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field

import numpy as np

from render.objects import MAX_GRASP_WIDTH
from render.preprocess import PreprocessError
from robot.baselines import Candidate
from robot.clutter.perception import segment_scene, topmost_first
from robot.clutter.scene import ClutterScene
from robot.execution import execute_grasp
from robot.execution.contacts import held_object
from robot.observation import Observation, Proposals
from robot.scene import SettleError
from robot.segmentation import Segmentation, SegmentationError
from robot.trial import feasible_pose, observe

ENDS = ("clear", "failures", "attempts", "error")


@dataclass
class Attempt:
    """One grasp attempt of an episode (metres, seconds; object ids of the scene's objects)."""

    index: int
    success: bool = False
    reason: str = "error"
    clusters: int = 0  # clusters (or simulator objects) segmented
    cluster: int | None = None  # place in the top-most-first order of the cluster grasped
    candidates: int = 0
    tried: int = 0
    proposer: str = ""
    nearest_distance: float | None = None  # DGCM-Net's nearest feature distance there
    target: str | None = None  # the object nearest the executed grasp (ground truth)
    removed: str | None = None  # the object lifted, held and taken out
    fell: list[str] = field(default_factory=list)  # objects knocked off the table
    width: float | None = None
    T_world_grasp: list | None = None
    detail: str = ""
    seconds: dict[str, float] = field(default_factory=dict)
    demoted: int = 0  # candidates of the cluster grasped put last as repeats of stored failures
    failure_stored: bool = False  # this failed attempt was stored as a negative experience


@dataclass
class EpisodeRecord:
    """What one episode did, JSON-ready; ``trial_id`` is '<kind>/<scene index>'."""

    trial_id: str
    method: str
    kind: str
    scene_index: int
    seed: int
    segmentation: str
    objects: list[str]
    classes: list[str]
    attempts: list[dict] = field(default_factory=list)
    removed: list[str] = field(default_factory=list)
    fell: list[str] = field(default_factory=list)
    ended: str = "error"
    detail: str = ""
    seconds: float = 0.0

    def to_json(self) -> dict:
        return asdict(self)


def episode_end(
    successes: list[bool], left: int, objects: int, max_failures: int = 2, extra: int = 2
) -> str | None:
    """Why an episode ends after attempts with ``successes`` and ``left`` objects on the table:
    'clear', 'failures' (the last ``max_failures`` failed), 'attempts' (``objects + extra``
    made), or None (go on)."""
    if left == 0:
        return "clear"
    if len(successes) >= max_failures and not any(successes[-max_failures:]):
        return "failures"
    if len(successes) >= objects + extra:
        return "attempts"
    return None


def run_attempts(
    objects: int,
    attempt: Callable[[int], Attempt],
    left: Callable[[], int],
    max_failures: int = 2,
    extra: int = 2,
) -> tuple[list[Attempt], str]:
    """Call ``attempt(k)`` for k = 0, 1, ... until :func:`episode_end` says why not, ``left()``
    counting the objects on the table; the attempts and the reason."""
    attempts: list[Attempt] = []
    while True:
        end = episode_end([a.success for a in attempts], left(), objects, max_failures, extra)
        if end is not None:
            return attempts, end
        attempts.append(attempt(len(attempts)))


def first_feasible(
    scene: ClutterScene, T_world_camera: np.ndarray, candidates: list[Candidate], limit: int
) -> tuple[Candidate | None, int, str | None]:
    """(the first feasible of at most ``limit`` candidates, best first, or None; how many were
    tried; the first reason one was not: 'too-wide', 'unreachable', 'collision', ...)."""
    first, tried = None, 0
    for candidate in candidates[:limit]:
        tried += 1
        if candidate.width > MAX_GRASP_WIDTH:
            first = first or "too-wide"
            continue
        T_cam, reason = feasible_pose(scene, T_world_camera, candidate)
        if reason is None:
            return Candidate(T_cam, candidate.width, candidate.score, candidate.kind), tried, first
        first = first or reason
    return None, tried, first


def proposal_sets(
    method,
    depth: np.ndarray,
    K: np.ndarray,
    clusters: list[Segmentation],
    T_world_camera: np.ndarray,
    seed: int,
) -> Iterator[tuple[int | None, Proposals]]:
    """(place of the cluster in ``clusters``, the method's proposals for it), lazily, in order;
    a method that proposes for a whole scene (``propose_scene``: a user's function, which gets
    every cluster's mask and picks the object itself) answers once, place None."""
    if not clusters:
        return
    whole_scene = getattr(method, "propose_scene", None)
    if whole_scene is not None:
        masks = [c.mask for c in clusters]
        yield None, whole_scene(depth, K, masks, T_world_camera, np.random.default_rng(seed))
        return
    for place, cluster in enumerate(clusters):
        try:
            proposals = method.propose(Observation(depth, K, cluster), np.random.default_rng(seed))
        except PreprocessError:  # a cluster too sparse for the method's crop: the next one
            proposals = Proposals([], source=getattr(method, "name", ""))
        yield place, proposals


def attempt_grasp(
    scene: ClutterScene,
    method,
    index: int,
    seed: int,
    *,
    segmentation: str = "depth",
    noise: bool = False,
    max_candidates: int = 10,
    keep_bottom: bool = False,
    observer: Callable[[str], None] | None = None,
) -> Attempt:
    """Attempt ``index`` of the episode of scene ``seed`` (module docstring); ``keep_bottom``
    as ``segment_object``'s."""
    record, t = Attempt(index), time.perf_counter()
    attempt_seed = int(seed) * 7919 + 104_729 * (index + 1)
    try:
        depth = observe(scene, attempt_seed if noise else None)
        try:
            found = segment_scene(scene, depth, segmentation, attempt_seed, keep_bottom)
            clusters = topmost_first(found)
        except SegmentationError as error:
            clusters, record.detail = [], f"segmentation: {error}"
        record.clusters = len(clusters)
        T_world_camera = scene.T_world_camera()
        chosen, first_reason = None, None
        sets = proposal_sets(method, depth, scene.K, clusters, T_world_camera, attempt_seed)
        for place, proposals in sets:
            record.candidates += len(proposals.candidates)
            chosen, tried, reason = first_feasible(
                scene, T_world_camera, proposals.candidates, max_candidates
            )
            record.tried += tried
            first_reason = first_reason or reason
            if chosen is not None:
                record.cluster, record.proposer = place, proposals.source
                if np.isfinite(proposals.nearest_distance):
                    record.nearest_distance = float(proposals.nearest_distance)
                break
        record.seconds["select"] = round(time.perf_counter() - t, 4)
        if chosen is None:
            reason = first_reason or "no-proposal"
            record.reason = "no-proposal" if reason == "too-wide" else reason
            record.detail = record.detail or f"no feasible candidate in {len(clusters)} clusters"
        else:
            T_world = T_world_camera @ chosen.T_cam_grasp
            record.T_world_grasp, record.width = T_world.tolist(), float(chosen.width)
            record.target = scene.objects[scene.aim(T_world)].object_id
            outcome = execute_grasp(scene, T_world, chosen.width, observer=observer)
            record.success, record.reason, record.detail = (
                outcome.success,
                outcome.reason,
                outcome.detail,
            )
            held = held_object(scene, scene.data) if outcome.success else None
            if held is not None:
                record.removed = scene.objects[held].object_id
                scene.remove(held)
            if outcome.success and held is None:  # held by the judge, not by both fingers now
                record.success, record.reason = False, "slipped"
        scene.go_home()
        scene.settle()
        record.fell = [scene.objects[k].object_id for k in scene.drop_fallen()]
    except Exception as error:  # an attempt that fails inside is a failure, never a crash
        record.success, record.reason = False, "error"
        record.detail = f"{type(error).__name__}: {error}\n{traceback.format_exc(limit=3)}"
    record.seconds["total"] = round(time.perf_counter() - t, 4)
    return record


def run_episode(
    scene: ClutterScene,
    method,
    record: EpisodeRecord,
    *,
    noise: bool = False,
    max_candidates: int = 10,
    max_failures: int = 2,
    extra_attempts: int = 2,
    keep_bottom: bool = False,
    observer: Callable[[str], None] | None = None,
    after_attempt: Callable[[Attempt], None] | None = None,
) -> EpisodeRecord:
    """Lay ``scene`` out for ``record.seed`` and run the episode into ``record`` (its attempts,
    the objects removed and fallen, why it ended); ``observer`` as ``execute_grasp``'s,
    ``keep_bottom`` as ``segment_object``'s; ``after_attempt`` sees each attempt as it ends
    (before the next is made) and may fill in its fields."""
    t = time.perf_counter()
    try:
        scene.reset(record.seed)
    except SettleError as error:
        record.ended, record.detail = "error", str(error)
        return record

    def attempt(k: int) -> Attempt:
        made = attempt_grasp(
            scene,
            method,
            k,
            record.seed,
            segmentation=record.segmentation,
            noise=noise,
            max_candidates=max_candidates,
            keep_bottom=keep_bottom,
            observer=observer,
        )
        if after_attempt is not None:
            after_attempt(made)
        return made

    attempts, record.ended = run_attempts(
        len(scene.objects), attempt, lambda: int(scene.in_scene.sum()), max_failures, extra_attempts
    )
    record.attempts = [asdict(a) for a in attempts]
    record.removed = [a.removed for a in attempts if a.removed]
    record.fell = [name for a in attempts for name in a.fell]
    record.seconds = round(time.perf_counter() - t, 3)
    return record
