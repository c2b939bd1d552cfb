"""Grasp proposal methods for trials: ``dgcm``, ``antipodal``, ``heightmap`` and ``fused``.

Every method maps one observation (head-camera depth, intrinsics, the segmentation) to
:class:`robot.baselines.Candidate` grasps in the camera frame, best first:

- ``dgcm``: DGCM-Net proposals from the experience database, clustered as the paper
  (:class:`dgcmjax.experience.proposer.GraspProposer`; a cluster's score is its summed score).
- ``antipodal``: the GPD-like baseline (:func:`robot.baselines.antipodal_grasps`), clustered.
- ``heightmap``: the HAF-like baseline (:func:`robot.baselines.heightmap_grasps`).
- ``fused``: both sets ranked on one scale, the baseline's geometric score of each pose averaged
  with DGCM-Net's experience near it (:func:`robot.fusion.fuse_union`; the paper's rule,
  :func:`dgcmjax.experience.clustering.fuse_scores`, rescored only the baseline's).
- a user's own function, ``PATH.py:FUNCTION`` or ``package.module:FUNCTION``
  (:mod:`robot.user_method`; docs/design.md section 6, "Plugging in your own method").
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import replace

import numpy as np

from dgcmjax.experience.transfer import DEFAULT_SETTINGS, TransferSettings
from robot.baselines import Candidate, antipodal_grasps, heightmap_grasps
from robot.fusion import fuse_union
from robot.levelling import levelled
from robot.observation import Observation, Proposals

METHODS = ("dgcm", "antipodal", "heightmap", "fused")
MODEL_METHODS = ("dgcm", "fused")  # the methods that need a model and an experience database


class DgcmMethod:
    """DGCM-Net proposals from an experience store (``knn`` + ``get_many``)."""

    name = "dgcm"

    def __init__(self, model, store, settings: TransferSettings = DEFAULT_SETTINGS) -> None:
        from dgcmjax.experience.proposer import GraspProposer

        self.proposer = GraspProposer(model, store, settings=settings)
        self.last = None  # the last ProposalResult (raw proposals for fusion, drawing)

    def propose(self, observation: Observation, rng: np.random.Generator) -> Proposals:
        """The clusters' grasps, best first, each levelled to the table's normal when it is
        near vertical (:func:`robot.levelling.levelled`: no tilt passes from a stored success to
        the next transfer) and its opening refitted at the levelled pose."""
        from dgcmjax.experience.proposer import refit_widths

        seg = observation.segmentation
        result = self.proposer.propose(observation.depth, seg.mask, observation.K)
        self.last = result
        level = [
            replace(c, T_cam_grasp=levelled(c.T_cam_grasp, seg.plane)) for c in result.clusters
        ]
        crop = result.crop
        level = refit_widths(
            level, result.proposals, crop.points[crop.mask], self.proposer.settings
        )
        candidates = [
            Candidate(c.T_cam_grasp, c.width, c.score, kind="dgcm", support=len(c.members))
            for c in level
        ]
        return Proposals(candidates, result.nearest_distance, dict(result.timings_ms), "dgcm")


class AntipodalMethod:
    name = "antipodal"

    def propose(self, observation: Observation, rng: np.random.Generator) -> Proposals:
        seg = observation.segmentation
        candidates = antipodal_grasps(seg.points, observation.normals, seg.plane, rng=rng)
        return Proposals(candidates, source="antipodal")


class HeightmapMethod:
    name = "heightmap"

    def propose(self, observation: Observation, rng: np.random.Generator) -> Proposals:
        seg = observation.segmentation
        return Proposals(heightmap_grasps(seg.points, seg.plane), source="heightmap")


class FusedMethod:
    """Both methods' candidates ranked on one scale: the baseline's geometric score of each pose
    averaged with DGCM-Net's experience near it (:func:`robot.fusion.fuse_union`)."""

    name = "fused"

    def __init__(self, dgcm: DgcmMethod) -> None:
        self.dgcm = dgcm
        self.antipodal = AntipodalMethod()

    def propose(self, observation: Observation, rng: np.random.Generator) -> Proposals:
        base = self.antipodal.propose(observation, rng)
        experience = self.dgcm.propose(observation, rng)
        seg = observation.segmentation
        fused = fuse_union(
            base.candidates,
            experience.candidates,
            seg.points,
            observation.normals,
            seg.plane,
        )
        sets = {"antipodal": base.candidates, "dgcm": experience.candidates}
        return Proposals(fused, experience.nearest_distance, experience.timings_ms, "fused", sets)


class IncrementalMethod:
    """The paper's incremental rule: DGCM-Net once its nearest experience is nearer than
    ``switch_distance`` (and it proposes something), the baseline otherwise; and the baseline
    for the attempt after one of DGCM-Net's fails (this project's addition: a near experience
    of another object whose transfer failed gets the object a stored success of its own, where
    the paper's rule would keep retrying it; docs/design.md section 6)."""

    name = "incremental"

    def __init__(self, dgcm: DgcmMethod, baseline, switch_distance: float) -> None:
        self.dgcm, self.baseline, self.switch_distance = dgcm, baseline, switch_distance
        self.baseline_next = False  # DGCM-Net's last attempt on this object failed

    def record_outcome(self, proposer: str, success: bool) -> None:
        """Tell the rule how the last attempt ended: who proposed it, and whether it held."""
        self.baseline_next = proposer == DgcmMethod.name and not success

    def propose(self, observation: Observation, rng: np.random.Generator) -> Proposals:
        experience = self.dgcm.propose(observation, rng)
        near = experience.nearest_distance < self.switch_distance
        if near and experience.candidates and not self.baseline_next:
            return experience
        base = self.baseline.propose(observation, rng)
        base.nearest_distance = experience.nearest_distance
        return base


class FirstProposing:
    """A chain of methods: the candidates of the first one that proposes any.

    For baselines (``make_method("antipodal,heightmap")``): the antipodal one needs 1 cm of seen
    surface between the fingers along the approach; of a tape roll 12 mm high, lying flat, the
    camera sees the top 6 mm above segmentation's contact band, so it proposes nothing, where
    the height map still pinches the roll's wall from above.
    """

    def __init__(self, methods: Iterable) -> None:
        self.methods = list(methods)
        if not self.methods:
            raise ValueError("a method chain needs at least one method")
        self.name = ",".join(m.name for m in self.methods)

    def propose(self, observation: Observation, rng: np.random.Generator) -> Proposals:
        for method in self.methods:
            proposals = method.propose(observation, rng)
            if proposals.candidates:
                break
        return proposals


#: Users' methods by name (:func:`register_method`), which :func:`make_method` returns.
USER_METHODS: dict[str, object] = {}


def register_method(method) -> str:
    """Register a user's ``method`` (a :class:`robot.user_method.UserMethod`) under its name, so
    that ``make_method(name)`` and the experiments that call it (``run_trials``) find it;
    returns the name.

    Raises:
        ValueError: the name is a built-in method's (its records would mix with that method's).
    """
    if method.name in METHODS:
        raise ValueError(
            f"{method.name!r} is a built-in method's name: rename the function "
            "(records and tables name a method by its function's name)"
        )
    USER_METHODS[method.name] = method
    return method.name


def make_method(name: str, model=None, store=None, settings: TransferSettings = DEFAULT_SETTINGS):
    """The method ``name`` (one of ``METHODS``, a registered user's method, ``PATH.py:FUNCTION``
    or ``package.module:FUNCTION`` loaded now (:func:`robot.user_method.load_user_method`), or
    several joined by commas: the first of them that proposes anything,
    :class:`FirstProposing`); ``dgcm`` and ``fused`` need a model and store, and transfer
    grasps with ``settings``."""
    if "," in name:
        return FirstProposing(
            make_method(n.strip(), model, store, settings) for n in name.split(",")
        )
    if ":" in name:
        from robot.user_method import load_user_method

        return load_user_method(name)
    if name in USER_METHODS:
        return USER_METHODS[name]
    if name not in METHODS:
        raise ValueError(
            f"unknown method {name!r}: choose one of {', '.join(METHODS)}, "
            "or your own function as PATH.py:FUNCTION or package.module:FUNCTION"
        )
    if name in MODEL_METHODS and (model is None or store is None):
        raise ValueError(f"method {name!r} needs a model (--model) and an experience database")
    if name == "dgcm":
        return DgcmMethod(model, store, settings)
    if name == "fused":
        return FusedMethod(DgcmMethod(model, store, settings))
    return AntipodalMethod() if name == "antipodal" else HeightmapMethod()
