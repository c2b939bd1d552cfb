"""The headline experiments end to end on the smoke protocol with the bundled model:
``evaluate.py offline`` (accuracy curves and the transfer matrix), ``evaluate.py incremental``
(experience grows and takes over), ``evaluate.py trials --video`` (a GIF of the trial) and
``python -m dgcmjax.commands.transfer_accuracy`` (score_queries on rendered views). Each checks
what a broken pipeline would get wrong, not only that the command exits 0."""

import functools
import itertools
import json

import numpy as np
import pytest
from conftest import BUNDLED_MODEL, REPO
from PIL import Image, ImageSequence

from dgcmjax.commands import transfer_accuracy
from dgcmjax.experience.database import ExperienceDB
from dgcmjax.network.loading import model_fingerprint
from robot import evaluate
from robot.experiments import incremental

SMOKE = REPO / "configs" / "trials" / "smoke.py"


def run(command: str, *args: str) -> None:
    """``python evaluate.py COMMAND --config SMOKE ARGS`` in this process; it must exit 0."""
    assert evaluate.main([command, "--config", str(SMOKE), *args]) == 0


def test_offline_reports_curves_and_a_transfer_matrix_that_agree(tmp_path):
    """Two head-camera objects (the smoke protocol's can and mug, instance 5), 10 views each.

    With one target instance a class, the same-class database of one experience holds exactly
    the query object's first view, as the transfer matrix's diagonal does: the two paths must
    give the same accuracy. The bundled model's all-class accuracy with one experience is 0.95
    on the paper protocol's head-camera views (docs/results.md, 4 classes x 3 instances); for
    these 18 queries, fewer than 13 correct has a binomial probability under 1e-3 at p = 0.949.
    """
    out, summary_path = tmp_path / "offline", tmp_path / "offline.json"
    run(
        "offline",
        "--out",
        str(out),
        "--json",
        str(summary_path),
        "--config.offline_objects=can,mug",
    )
    summary = json.loads(summary_path.read_text())
    assert summary["experiences_per_instance"] == [1, 2, 3, 4, 5]
    views = summary["views_per_instance"]
    for database in ("same-class", "all"):
        curves = summary["accuracy"][database]
        assert set(curves) == {"can", "mug", "overall"}
        for name, values in curves.items():
            assert len(values) == 5 and all(0.0 <= v <= 1.0 for v in values), (name, values)
        # 'overall' is the mean over the queries; both objects have views - n of them.
        for k in range(5):
            assert curves["overall"][k] == pytest.approx((curves["can"][k] + curves["mug"][k]) / 2)
    matrix = summary["transfer_matrix"]
    assert matrix["objects"] == ["can-005", "mug-005"]
    accuracy = np.array(matrix["accuracy"])
    assert accuracy.shape == (2, 2) and np.all((accuracy >= 0) & (accuracy <= 1))
    queries = views - 1  # each object's views after its one experience
    assert np.allclose(accuracy * queries, np.round(accuracy * queries))  # counts of queries
    same_class = summary["accuracy"]["same-class"]
    assert accuracy[0, 0] == pytest.approx(same_class["can"][0])
    assert accuracy[1, 1] == pytest.approx(same_class["mug"][0])
    correct = round(summary["accuracy"]["all"]["overall"][0] * 2 * queries)
    assert correct >= 13, summary["accuracy"]["all"]
    assert Image.open(summary["plot"]).format == "PNG"


def run_incremental(out, monkeypatch, *flags: str) -> dict:
    """``evaluate.py incremental`` of the smoke protocol into ``out``, 2 attempts at least and
    the real stop rule with a window of 1 attempt after the second success instead of 10
    (tests/test_evaluation.py checks the rule itself): so 2 or 3 attempts; its summary."""
    monkeypatch.setattr(
        incremental,
        "attempts_needed",
        functools.partial(incremental.attempts_needed, window=1),
    )
    summary_path = out.with_name(out.name + ".json")
    base = ["--config.incremental_attempts=2", "--config.experience_grasps=top"]
    run("incremental", "--out", str(out), "--json", str(summary_path), *base, *flags)
    return json.loads(summary_path.read_text())


def test_incremental_stores_successes_and_switches_to_experience_when_near(tmp_path, monkeypatch):
    """The smoke protocol's jar (a class absent from the prior experience of a can and a mug).

    2 or 3 attempts (:func:`run_incremental`). Checked: each attempt follows the switching rule
    (DGCM-Net only when its nearest experience is nearer than switch_distance), every success is
    stored in the object's database, and once one is, the next attempt's nearest experience is
    nearer than the first attempt's, which saw only other classes.
    """
    out = tmp_path / "incremental"
    summary = run_incremental(
        out, monkeypatch, "--config.learn_from_failures=False"
    )  # successes only
    (object_id,) = summary["objects"]
    jar = summary["objects"][object_id]
    assert jar["class_name"] == "jar"
    successes, distances = jar["success"], jar["nearest_distance"]
    assert len(successes) == incremental.attempts_needed(successes, 2, window=1)
    lines = (out / "incremental" / object_id / "attempts.jsonl").read_text().splitlines()
    assert len(lines) == len(successes)
    switch = summary["switch_distance"]
    for proposer, distance in zip(jar["proposer"], distances, strict=True):
        assert distance is not None and distance >= 0
        if proposer == "dgcm":
            assert distance < switch
        else:
            assert proposer != "dgcm" and proposer, proposer
    assert sum(jar["failures"].values()) == successes.count(False)
    database = out / "incremental" / object_id / "experiences"
    with ExperienceDB.open(database, model_fingerprint(BUNDLED_MODEL)) as db:
        stored = {g.source for g in db.groups() if g.source.startswith("trial:")}
    assert stored <= {f"trial:{object_id}/{a}" for a, s in enumerate(successes) if s}
    assert any(successes), jar["failures"]
    assert stored, "no success was stored"
    first = min(int(s.rsplit("/", 1)[1]) for s in stored)
    if first + 1 < len(distances):  # an attempt after the first stored success
        assert min(distances[first + 1 :]) < distances[0], distances
    assert Image.open(summary["plot"]).format == "PNG"


def test_same_pose_attempts_repeat_the_scene_and_a_deterministic_baseline_repeats_its_grasp(
    tmp_path, monkeypatch
):
    """``--config.incremental_same_pose=True``: every attempt on an object runs from its first
    attempt's seed, so the height map (no randomness, nothing learnt: DGCM-Net never takes over
    and no failure is stored) executes the same grasp, to the bit, and meets the same outcome."""
    out = tmp_path / "incremental"
    flags = ["--config.incremental_same_pose=True", "--config.learn_from_failures=False"]
    flags += ["--config.incremental_baseline=heightmap", "--config.switch_distance=0"]
    summary = run_incremental(out, monkeypatch, *flags)
    assert summary["same_pose"] is True
    (object_id,) = summary["objects"]
    lines = (out / "incremental" / object_id / "attempts.jsonl").read_text().splitlines()
    records = [json.loads(line) for line in lines]
    assert len(records) >= 2 and {r["proposer"] for r in records} == {"heightmap"}
    assert len({r["seed"] for r in records}) == 1
    assert all(r["T_world_grasp"] == records[0]["T_world_grasp"] for r in records)
    assert len({r["success"] for r in records}) == 1


def test_a_trial_video_is_an_animation_of_the_trial(tmp_path):
    """One heightmap trial of the smoke can with ``--video``: the GIF holds the frames the
    trial's observer rendered (480 x 360), and the robot moves, so they are not all alike."""
    gif, summary_path = tmp_path / "trial.gif", tmp_path / "trials.json"
    args = ["--method", "heightmap", "--objects", "can", "--config.poses_per_object=1"]
    run(
        "trials",
        *args,
        "--out",
        str(tmp_path / "trials"),
        "--video",
        str(gif),
        "--json",
        str(summary_path),
    )
    summary = json.loads(summary_path.read_text())
    assert summary["video"] == str(gif) and summary["trials"] == 1
    with Image.open(gif) as image:
        assert image.format == "GIF" and image.size == (480, 360)
        frames = [
            np.asarray(f.convert("RGB"), dtype=np.int16) for f in ImageSequence.Iterator(image)
        ]
    assert len(frames) >= 5
    assert all(f.std() > 5 for f in frames)  # a rendered scene, not a blank frame
    changes = [np.abs(b - a).mean() for a, b in itertools.pairwise(frames)]
    assert sum(c > 0 for c in changes) >= len(changes) // 2, changes
    assert np.abs(frames[-1] - frames[0]).mean() > 1.0


def test_transfer_accuracy_scores_every_query_and_leaves_the_instance_out(tmp_path, capsys):
    """Cans and mugs of instances 5 and 6, 4 views each, one experience: 12 queries a setting.

    Each record's verdict is the paper's metric on its own errors; the accuracy is the mean of
    the verdicts; with the query's instance left out no nearest experience is that instance.
    docs/results.md measures 1.000 with one experience (132 of 132 queries), so p >= 0.949 at
    99.9 % (Clopper-Pearson); fewer than 8 of 12 correct has a probability under 3e-4 there.
    """
    out = tmp_path / "offline.json"
    args = ["--classes", "can,mug", "--instances", "5,6", "--views", "4", "--experiences", "1"]
    assert transfer_accuracy.main([*args, "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    printed = capsys.readouterr().out
    assert report["model"] == str(BUNDLED_MODEL) and report["views_per_instance"] == 4
    for setting in ("all", "other-instances"):
        result = report["results"][setting]["1"]
        records = result["records"]
        assert result["queries"] == len(records) == 4 * 3
        assert f"{setting}, 1 experience(s) per instance" in printed
        for r in records:
            metric = r["translation_error_m"] < 0.05 and r["rotation_error_deg"] < 15.0
            assert r["correct"] == metric
        for name in ("can", "mug"):
            verdicts = [r["correct"] for r in records if r["class_name"] == name]
            assert len(verdicts) == 6
            assert result["accuracy"][name] == pytest.approx(np.mean(verdicts))
        assert result["accuracy"]["overall"] == pytest.approx(
            np.mean([r["correct"] for r in records])
        )
    left_out = report["results"]["other-instances"]["1"]["records"]
    assert all(r["nearest_object"] != r["object_id"] for r in left_out)
    everything = report["results"]["all"]["1"]["records"]
    assert sum(r["correct"] for r in everything) >= 8, everything


def test_clutter_stores_a_failure_and_tries_its_repeat_last(tmp_path, monkeypatch):
    """``evaluate.py clutter --config.learn_from_failures=True`` with every execution faked to
    miss, so the scene never changes: the first attempt's grasp is stored as a failure in the
    run's copy of the experience (the prior keeps none), and the second attempt, on the same
    objects seen again, puts the candidate that repeats it last."""
    from robot.clutter import episode
    from robot.execution.config import GraspOutcome

    def miss(scene, T_world, width, observer=None):
        return GraspOutcome(False, "missed", float("nan"), 0.0, detail="faked")

    monkeypatch.setattr(episode, "execute_grasp", miss)
    out, summary_path = tmp_path / "clutter", tmp_path / "clutter.json"
    flags = ["--config.objects=can,mug", "--config.target_instances=(5,)"]
    flags += ["--config.experience_instances=(0,)", "--config.experience_views=1"]
    flags += ["--config.experience_trials=0", "--config.experience_grasps=top"]
    flags += ["--config.kinds=packed", "--config.scenes=1", "--config.objects_per_scene=2"]
    flags += ["--config.learn_from_failures=True"]
    config = str(REPO / "configs" / "trials" / "clutter.py")
    argv = ["clutter", "--config", config, "--method", "dgcm", "--out", str(out)]
    assert evaluate.main([*argv, "--json", str(summary_path), *flags]) == 0
    summary = json.loads(summary_path.read_text())
    assert summary["learn_from_failures"] is True
    (record,) = [json.loads(line) for line in (out / "clutter-dgcm-depth-failures.jsonl").open()]
    first, second = record["attempts"]  # two failures in a row end the episode
    assert first["reason"] == second["reason"] == "missed"
    assert first["failure_stored"] and second["failure_stored"]
    assert first["demoted"] == 0 and second["demoted"] >= 1
    assert summary["packed"]["failures_stored"] == 2
    fingerprint = model_fingerprint(BUNDLED_MODEL)
    with ExperienceDB.open(out / "experiences", fingerprint) as prior:
        assert {g.outcome for g in prior.groups()} == {"succeeded"}
    with ExperienceDB.open(out / "clutter-dgcm-depth-failures-experiences", fingerprint) as db:
        failed = {g.source for g in db.groups() if g.outcome == "failed"}
    assert failed == {"trial:packed/0/0", "trial:packed/0/1"}
