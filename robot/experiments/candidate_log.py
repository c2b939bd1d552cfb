"""Candidate logging for the trial experiment (``evaluate.py trials --log-candidates``).

One JSON line a trial in ``OUT/candidates-<method>.jsonl``: every candidate set the method ranked
(``Proposals.sets``: for ``fused`` both ``antipodal``'s and ``dgcm``'s; otherwise its own), each
candidate's camera-frame pose, score, width, kind, the antipodal baseline's geometric quality at
its pose (:func:`robot.baselines.pose_quality`) and the trial's verdict on it had it been tried
first (None when feasible, else 'too-wide', 'unreachable', 'collision': checked on the settled
scene before anything moves); which DGCM-Net candidates lie within 5 cm and 15 degrees of which
antipodal ones; what the paper's rule (:func:`dgcmjax.experience.clustering.fuse_scores`) ranks
first; the method's final order and the trial's outcome.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from dgcmjax.experience.clustering import fuse_scores, is_near
from render.objects import MAX_GRASP_WIDTH
from robot.baselines import Candidate, pose_quality
from robot.observation import Observation, Proposals
from robot.scene import Scene
from robot.trial import TrialRecord, feasible_pose


def verdict(scene: Scene, candidate: Candidate) -> str | None:
    """What ``run_trial`` would find trying ``candidate`` first: None (feasible) or its reason."""
    if candidate.width > MAX_GRASP_WIDTH:
        return "too-wide"
    return feasible_pose(scene, scene.T_world_camera(), candidate)[1]


def describe_set(
    scene: Scene, observation: Observation, candidates: list[Candidate], top: int
) -> list[dict]:
    """JSON-ready descriptions of the first ``top`` candidates (module docstring)."""
    shown = candidates[:top]
    if not shown:
        return []
    seg = observation.segmentation
    poses = np.stack([c.T_cam_grasp for c in shown])
    quality, _ = pose_quality(seg.points, observation.normals, seg.plane, poses)
    return [
        {
            "T_cam_grasp": np.round(c.T_cam_grasp, 5).tolist(),
            "score": c.score,
            "width": c.width,
            "kind": c.kind,
            "support": c.support,
            "quality": float(q),
            "verdict": verdict(scene, c),
        }
        for c, q in zip(shown, quality, strict=True)
    ]


def near_pairs(dgcm: list[Candidate], antipodal: list[Candidate]) -> list[list[int]]:
    """[[i, j]]: DGCM-Net candidate i lies within 5 cm and 15 degrees of antipodal candidate j."""
    return [
        [i, j]
        for i, a in enumerate(dgcm)
        for j, b in enumerate(antipodal)
        if is_near(a.T_cam_grasp, b.T_cam_grasp)
    ]


def paper_rule_first(dgcm: list[Candidate], antipodal: list[Candidate]) -> int | None:
    """Index of the antipodal candidate the paper's rule ranks first (DGCM-Net's clusters as its
    experience), None without antipodal candidates."""
    if not antipodal:
        return None
    scores = fuse_scores(
        [c.T_cam_grasp for c in antipodal],
        [c.score for c in antipodal],
        [c.T_cam_grasp for c in dgcm],
        [c.score for c in dgcm],
    )
    return int(np.argmax(scores))


class CandidateLog:
    """A method wrapped so that every trial's candidate sets are written (module docstring).

    Set ``scene`` before each object's trials; ``propose`` describes the candidates on the
    settled scene, ``write`` appends them with the trial's record.
    """

    def __init__(self, method, path: Path, top: int) -> None:
        self.method, self.path, self.top = method, Path(path), top
        self.name = method.name
        self.scene: Scene | None = None
        self.pending: dict = {}

    def propose(self, observation: Observation, rng: np.random.Generator) -> Proposals:
        if self.scene is None:
            raise RuntimeError("CandidateLog.scene must be set before a trial proposes")
        proposals = self.method.propose(observation, rng)
        sets = proposals.sets or {proposals.source: proposals.candidates}
        self.pending = {
            "sets": {
                name: describe_set(self.scene, observation, c, self.top) for name, c in sets.items()
            },
            "final": describe_set(self.scene, observation, proposals.candidates, self.top),
        }
        if "dgcm" in sets and "antipodal" in sets:
            dgcm, antipodal = sets["dgcm"][: self.top], sets["antipodal"][: self.top]
            self.pending["near"] = near_pairs(dgcm, antipodal)
            self.pending["paper_rule_first"] = paper_rule_first(dgcm, antipodal)
        return proposals

    def write(self, record: TrialRecord) -> None:
        """Append the last proposal's description with ``record``'s outcome; then forget it."""
        line = {
            "trial_id": record.trial_id,
            "method": record.method,
            "class_name": record.class_name,
            "success": record.success,
            "reason": record.reason,
            "tried": record.tried,
            **self.pending,
        }
        with self.path.open("a") as f:
            f.write(json.dumps(line) + "\n")
        self.pending = {}
