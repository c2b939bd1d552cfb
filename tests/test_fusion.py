"""Fusion of DGCM-Net with the antipodal baseline (robot/fusion.py) and the pose-scoring function
it ranks with (robot.baselines.pose_quality), on hand-made clouds of a standing cylinder."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_perception import TABLE_PLANE, UP, cylinder_cloud

from dgcmjax.experience.clustering import experience_support, fuse_scores
from render.objects import make_procedural
from robot.baselines import Candidate, antipodal_grasps, pose_quality
from robot.experiments.candidate_log import CandidateLog
from robot.fusion import experience_of, fuse_union, fused_scores
from robot.methods import AntipodalMethod
from robot.scene import Scene
from robot.trial import run_trial

TYPICAL_EXPERIENCE = 0.6  # exp(-||f_i - f_e||) at a feature distance of 0.5, a close neighbour


@pytest.fixture(scope="module")
def cylinder():
    """(points, normals) of a standing 7 cm can and the baseline's raw and clustered grasps."""
    points, normals = cylinder_cloud(radius=0.035, height=0.12)
    raw = antipodal_grasps(
        points, normals, TABLE_PLANE, rng=np.random.default_rng(0), samples=40, cluster=False
    )
    grasps = antipodal_grasps(
        points, normals, TABLE_PLANE, rng=np.random.default_rng(0), samples=40
    )
    return points, normals, raw, grasps


def shifted(c: Candidate, offset: np.ndarray, kind: str = "dgcm") -> Candidate:
    """``c`` moved by (3,) ``offset`` metres in the camera frame."""
    T = c.T_cam_grasp.copy()
    T[:3, 3] += offset
    return Candidate(T, c.width, TYPICAL_EXPERIENCE, kind)


def test_pose_quality_is_the_baselines_score_for_its_own_candidates(cylinder):
    """The baseline's candidates come out of one re-fit round on the same cloud; fitting them
    again moves them by float32 rounding (~1e-7 m, against 2 mm voxels and 4 mm contact bands),
    so every contact and check is the same and the scores agree to double rounding."""
    points, normals, raw, _ = cylinder
    quality, fit = pose_quality(
        points, normals, TABLE_PLANE, np.stack([c.T_cam_grasp for c in raw])
    )
    np.testing.assert_allclose(quality, [c.score for c in raw], rtol=0, atol=1e-12)
    assert fit.valid.all()


def test_pose_quality_is_zero_away_from_the_object_and_for_no_pose(cylinder):
    points, normals, raw, _ = cylinder
    away = np.stack([shifted(c, 0.3 * UP).T_cam_grasp for c in raw[:5]])  # 30 cm above the can
    assert not pose_quality(points, normals, TABLE_PLANE, away)[0].any()
    assert pose_quality(points, normals, TABLE_PLANE, np.zeros((0, 4, 4)))[0].shape == (0,)


def test_experience_support_is_the_paper_rules_experience_term(cylinder):
    """fuse_scores = (min-max normalised baseline score + support) / 2, so support is recovered
    from it exactly."""
    _, _, _, grasps = cylinder
    poses = [c.T_cam_grasp for c in grasps]
    scores = np.array([c.score for c in grasps])
    experience = [poses[0], shifted(grasps[0], np.array([0.01, 0.0, 0.0])).T_cam_grasp]
    support = experience_support(poses, experience, [0.8, 0.4])
    assert support[0] == pytest.approx(0.6)
    normalised = (scores - scores.min()) / (scores.max() - scores.min())
    np.testing.assert_allclose(
        fuse_scores(poses, scores, experience, [0.8, 0.4]), (normalised + support) / 2
    )


def fuse(cylinder, antipodal, dgcm):
    points, normals, _, _ = cylinder
    return fuse_union(antipodal, dgcm, points, normals, TABLE_PLANE)


def test_geometry_overrules_experience_proposing_grasps_off_the_object(cylinder):
    """DGCM-Net wrong: its grasps (well supported by its own proposals) close on air 30 cm above
    the can; the baseline's right. Nothing is between the fingers, so the hand fit fails and
    they score 0, last."""
    _, _, _, grasps = cylinder
    wrong = [shifted(c, 0.3 * UP) for c in grasps[:3]]
    ranked = fuse(cylinder, grasps, wrong)
    assert ranked[0].kind.startswith("fused-") and not ranked[0].kind.endswith("dgcm")
    assert len(ranked) == len(grasps) + len(wrong)
    assert [c.score for c in ranked if c.kind == "fused-dgcm"] == [0.0] * len(wrong)


def test_experience_lifts_a_sound_grasp_over_the_baselines_unsupported_best(cylinder):
    """Baseline wrong: its top candidates are grasps experience does not support; DGCM-Net
    proposes a geometrically sound grasp (one of the baseline's lower-ranked poses) that its
    proposals support. The DGCM-Net grasp must come first, with (q + e) / 2 as its score."""
    points, normals, raw, grasps = cylinder
    q_best = pose_quality(points, normals, TABLE_PLANE, grasps[0].T_cam_grasp[None])[0][0]
    sound = next(c for c in raw if TYPICAL_EXPERIENCE + c.score > q_best and c.score > 0.5)
    right = Candidate(sound.T_cam_grasp, sound.width, TYPICAL_EXPERIENCE, "dgcm")
    far = [c for c in grasps if not np.allclose(c.T_cam_grasp[:3, 3], right.T_cam_grasp[:3, 3])]
    ranked = fuse(cylinder, far, [right])
    assert ranked[0].kind == "fused-dgcm"
    assert ranked[0].score == pytest.approx((sound.score + TYPICAL_EXPERIENCE) / 2, abs=1e-12)


def test_the_ranking_ignores_the_order_of_its_inputs(cylinder):
    _, _, raw, grasps = cylinder
    dgcm = [Candidate(c.T_cam_grasp, c.width, 3 * TYPICAL_EXPERIENCE, "dgcm", 3) for c in raw[::7]]
    first = fuse(cylinder, grasps, dgcm)
    rng = np.random.default_rng(1)
    again = fuse(cylinder, [grasps[k] for k in rng.permutation(len(grasps))], dgcm[::-1])
    assert [c.score for c in again] == [c.score for c in first]
    for a, b in zip(again, first, strict=True):
        np.testing.assert_array_equal(a.T_cam_grasp, b.T_cam_grasp)


def test_a_clusters_experience_is_its_members_mean_score():
    clusters = [Candidate(np.eye(4), 0.05, 1.5, "dgcm", 3), Candidate(np.eye(4), 0.05, 0.4, "dgcm")]
    np.testing.assert_allclose(experience_of(clusters), [0.5, 0.4])


def test_fused_scores_are_the_mean_where_the_fit_is_valid():
    scores = fused_scores(np.array([1.0, 0.0, 1.0]), np.array([0.0, 1.0, 1.0]), [True, True, False])
    assert scores.tolist() == [0.5, 0.5, 0.0]
    with pytest.raises(ValueError, match="must have one shape"):
        fused_scores(np.zeros(2), np.zeros(3), np.ones(2, bool))


def test_the_candidate_log_agrees_with_the_trial_it_describes(tmp_path):
    """The log's verdicts are checked on the settled scene before the trial tries anything;
    ``run_trial`` checks the same candidates in the same order, so the first one the log calls
    feasible is the one the trial executed (``tried`` counts up to it; the trial may back it off
    up to 1 cm along its approach, and the log rounds poses to 1e-5), and each candidate, a
    baseline cluster's best member, has antipodal contacts (quality > 0)."""
    scene = Scene(make_procedural("can", 5, seed=0))
    log = CandidateLog(AntipodalMethod(), tmp_path / "candidates.jsonl", top=10)
    log.scene = scene
    scene.reset(3)
    T_world_camera = scene.T_world_camera()  # where the trial's head camera looks from
    record = run_trial(scene, log, "can-005/0", 0, 3)
    log.write(record)
    scene.close()
    (line,) = (tmp_path / "candidates.jsonl").read_text().splitlines()
    entry = json.loads(line)
    shown = entry["sets"]["antipodal"]
    assert entry["trial_id"] == "can-005/0" and entry["final"] == shown and record.tried >= 1
    assert all(c["verdict"] is not None for c in shown[: record.tried - 1])
    assert shown[record.tried - 1]["verdict"] is None
    assert all(c["quality"] > 0 for c in shown)
    logged = T_world_camera @ np.array(shown[record.tried - 1]["T_cam_grasp"])
    executed = np.array(record.T_world_grasp)
    np.testing.assert_allclose(executed[:3, :3], logged[:3, :3], atol=1e-4)
    back = (logged[:3, 3] - executed[:3, 3]) @ logged[:3, 2]
    assert -1e-4 <= back <= 0.01 + 1e-4
    np.testing.assert_allclose(executed[:3, 3], logged[:3, 3] - back * logged[:3, 2], atol=1e-4)
