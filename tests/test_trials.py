"""Trials end to end on the smoke protocol: every method runs, records resume, experience grows."""

import json

import numpy as np
import pytest
from conftest import BUNDLED_MODEL, REPO

from dgcmjax.experience.transfer import DEFAULT_SETTINGS
from render.objects import make_procedural
from robot import evaluate
from robot.experiments.prior_experience import (
    build_experience_database,
    observe_on_table,
    success_recorder,
)
from robot.experiments.records import protocol_objects, transfer_settings
from robot.methods import DgcmMethod, IncrementalMethod, make_method
from robot.scene import Scene
from robot.trial import run_trial

SMOKE = REPO / "configs" / "trials" / "smoke.py"


def test_the_transfer_share_comes_from_the_config_and_a_bad_one_stops_the_command(tmp_path, capsys):
    from configs.loader import load_config

    assert transfer_settings(load_config(SMOKE, [])) == DEFAULT_SETTINGS
    plain = ["--config.transfer_roi_share=None", "--config.transfer_object_icp=False"]
    settings = transfer_settings(load_config(SMOKE, plain))
    assert settings.roi_share is None and not settings.object_icp
    out = tmp_path / "never"
    args = ["semantic", "--config", str(SMOKE), "--out", str(out), "--config.transfer_roi_share=2"]
    assert evaluate.main(args) == 2
    assert "transfer_roi_share" in capsys.readouterr().err and not out.exists()


def test_bad_objects_stop_the_command_with_one_message(tmp_path, capsys):
    args = ["trials", "--config", str(SMOKE), "--method", "heightmap", "--objects", "cna"]
    assert evaluate.main([*args, "--out", str(tmp_path / "trials")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "'cna' is not a procedural class" in err
    assert "Traceback" not in err


def test_trials_write_a_table_and_resume_without_redoing(tmp_path, capsys):
    out, summary = tmp_path / "trials", tmp_path / "heightmap.json"
    args = [
        "trials",
        "--config",
        str(SMOKE),
        "--method",
        "heightmap",
        "--out",
        str(out),
        "--json",
        str(summary),
        "--objects",
        "can",
        "--config.poses_per_object=2",
    ]
    assert evaluate.main(args) == 0
    first = json.loads(summary.read_text())
    assert first["method"] == "heightmap" and first["trials"] == 2
    assert set(first["success"]) == {"can", "overall"}
    assert first["trials_per_min"] > 0
    lines = (out / "trials-heightmap.jsonl").read_text().splitlines()
    assert len(lines) == 2
    # The heightmap baseline grasps an upright-ish can in both smoke poses today (2 of 2): at
    # least one success, so a run where every trial fails (a grasp frame off the object, fingers
    # that never close, a lift check that never passes) fails here. Physics decided it: every
    # success has fingers apart and the can lifted, and the summary counts the records.
    rows = [json.loads(line) for line in lines]
    successes = [row for row in rows if row["success"]]
    assert successes, [row["reason"] for row in rows]
    for row in successes:
        assert row["finger_gap_m"] > 0.004 and row["lifted_m"] > 0.02
    assert first["success"]["can"] == pytest.approx(len(successes) / len(rows))
    assert evaluate.main(args) == 0  # nothing left to do: the records are reused
    assert (out / "trials-heightmap.jsonl").read_text().splitlines() == lines
    assert json.loads(summary.read_text())["success"] == first["success"]
    # Ideal depth into the same --out would report the noisy records as ideal: refused.
    capsys.readouterr()
    assert evaluate.main([*args, "--config.depth_noise=False"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "depth_noise True then, False now" in err
    assert (out / "trials-heightmap.jsonl").read_text().splitlines() == lines


def test_a_typo_in_a_trial_config_key_is_an_error(capsys):
    assert (
        evaluate.main(
            ["trials", "--config", str(SMOKE), "--method", "dgcm", "--config.poses_per_objekt=3"]
        )
        == 2
    )
    assert "poses_per_object" in capsys.readouterr().err


def test_dgcm_trial_and_incremental_storage(tmp_path):
    from dgcmjax.network.loading import load_model

    model = load_model(BUNDLED_MODEL)
    objects = protocol_objects("can", (0,), 0)
    db = build_experience_database(
        tmp_path / "db", model, BUNDLED_MODEL, objects, views_per_object=1, seed=0
    )
    tops = sum(g.kind == "top" for g in objects[0].grasps)
    assert len(db) == 5 * tops  # one view, each top grasp with its four rotated duplicates
    target = make_procedural("can", 5, seed=0)
    scene = Scene(target)
    method = IncrementalMethod(DgcmMethod(model, db), make_method("heightmap"), 100.0)
    record = run_trial(
        scene,
        method,
        "can-005/0",
        0,
        3,
        on_success=success_recorder(db, model, target, "can-005/0"),
    )
    assert record.proposer == "dgcm" and np.isfinite(record.nearest_distance)
    assert record.success, record.detail
    assert len(db) == 5 * tops + 5  # the success was stored, with its duplicates
    assert {g.source for g in db.groups()} >= {"trial:can-005/0"}
    # After a DGCM-Net failure the next attempt is the baseline's, then DGCM-Net's again.
    method.record_outcome("dgcm", False)
    assert run_trial(scene, method, "can-005/1", 1, 4).proposer == "heightmap"
    method.record_outcome("heightmap", False)
    assert run_trial(scene, method, "can-005/2", 2, 5).proposer == "dgcm"
    scene.close()
    db.close()


@pytest.mark.parametrize("method", ["dgcm", "fused"])
def test_methods_that_need_experience_say_so(method):
    with pytest.raises(ValueError, match="needs a model"):
        make_method(method)


def test_a_baseline_chain_falls_back_on_a_tape_roll():
    """On a 12 mm tape roll lying on the table the antipodal baseline proposes nothing; the chain
    "antipodal,heightmap" answers with the height map's grasps, and the trial holds the roll."""
    scene = Scene(make_procedural("tape", 5, seed=0))
    observation = observe_on_table(scene, 11)
    rng = np.random.default_rng(0)
    assert not make_method("antipodal").propose(observation, rng).candidates
    chain = make_method("antipodal,heightmap")
    assert chain.name == "antipodal,heightmap"
    proposals = chain.propose(observation, rng)
    assert proposals.candidates and proposals.source == "heightmap"
    record = run_trial(scene, chain, "tape-005/0", 0, 11)
    assert record.success, record.reason
    scene.close()


def test_the_prior_experience_is_reused_only_under_the_settings_it_was_built_with(tmp_path):
    from configs.loader import load_config
    from robot.experiments.prior_experience import prior_experience
    from robot.experiments.records import PRIOR_FIELDS, keep_settings, run_settings, settings_path

    built = load_config(SMOKE, [])
    directory = tmp_path / "experiences"
    directory.mkdir()  # as a first run leaves it, its settings beside it
    keep_settings(settings_path(directory), run_settings(built, PRIOR_FIELDS), directory, False)
    changed = load_config(SMOKE, ["--config.experience_views=3"])
    with pytest.raises(ValueError, match="experience_views 1 then, 3 now"):
        prior_experience(changed, None, str(BUNDLED_MODEL), tmp_path)
    assert list(directory.iterdir()) == []  # refused before anything was built


def test_semantic_runs_on_two_mugs_and_accounts_for_every_view():
    """``evaluate.py semantic`` end to end on three mugs, two handle experiences each (stored
    mirrored too, the protocol's), two queries each: every view rendered is a query, an
    experience, unused or counted as hiding its handle, and the summary says how it was run.

    The transfer must put some best grasps on the handle: 3 of the 6 queries today (3 with the
    centre within 3 cm; docs/results.md: 33 of 48 at the paper's settings). The floor, 1 of 6,
    leaves two queries of margin; a transfer that keeps the experience's orientation (rotation
    replaced by the identity) gets none. Two mugs with one experience each, as this test ran
    before, put none on the handle, so no floor could be set there."""
    import dataclasses

    from configs.loader import load_config
    from dgcmjax.network.bundled import HANDLES_MODEL
    from robot.experiments.semantic import run_semantic

    config = load_config(
        SMOKE,
        [
            "--config.target_instances=(5,6,7)",
            "--config.semantic_experiences_per_mug=2",
            "--config.semantic_queries_per_mug=2",
        ],
    )
    summary = run_semantic(config, str(HANDLES_MODEL))
    assert summary["queries"] == 6 and summary["experiences_per_mug"] == 2
    assert summary["mirrored_experiences"] and summary["depth_noise"]
    assert summary["transfer"] == json.loads(json.dumps(dataclasses.asdict(DEFAULT_SETTINGS)))
    mugs = len(summary["views_per_mug"])
    assert mugs == 3
    used = summary["queries"] + mugs * summary["experiences_per_mug"]
    accounted = used + summary["views_with_handle_visible_unused"]
    assert accounted + summary["views_with_handle_hidden"] == sum(summary["views_per_mug"])
    assert 1 <= summary["on_handle_hits"] <= summary["on_handle_position_hits"] <= 6
    assert summary["on_handle"] == summary["on_handle_hits"] / 6


def test_a_run_of_some_protocol_objects_repeats_the_protocols_trials():
    """Trial seeds follow an object's place in the protocol, not in the run: ``--objects mug``
    runs the protocol's mug trials; an object outside it keeps its seeds whatever runs with it."""
    from configs.loader import load_config
    from robot.experiments.trials import seed_indices, trial_seed

    config = load_config(SMOKE, [])  # the protocol: can-005, mug-005

    def run(spec: str) -> list[int]:
        return seed_indices(config, protocol_objects(spec, (5,), 0), spec)

    assert run("can,mug") == [0, 1]
    assert run("mug") == [1] and run("mug,can") == [1, 0]
    jar = run("jar")
    assert jar[0] >= 2 and run("can,jar") == [0, *jar] and run("jar,mug") == [*jar, 1]
    assert trial_seed(config, run("mug")[0], 1) == trial_seed(config, run("can,mug")[1], 1)


def test_a_resume_under_another_protocol_is_refused_and_a_subset_repeats_its_seeds(
    tmp_path, capsys
):
    """A command pair: the smoke protocol (can, mug) with one pose, then
    ``--config.objects=mug --config.poses_per_object=2`` into the same --out. The second used to
    run ``mug-005/1`` with seed 1 (the mug first in its protocol) beside ``mug-005/0`` with seed
    1009 (second in the first one), exit 0. It is refused, naming ``objects``, and the log is
    unchanged; ``--objects mug`` (a subset of the same protocol) extends it with the protocol's
    own seed for ``mug-005/1``."""
    from configs.loader import load_config
    from robot.experiments.trials import trial_seed

    out = tmp_path / "trials"
    args = ["trials", "--config", str(SMOKE), "--method", "heightmap", "--out", str(out)]
    log = out / "trials-heightmap.jsonl"
    assert evaluate.main([*args, "--config.poses_per_object=1"]) == 0
    first = log.read_text()
    seeds = {r["trial_id"]: r["seed"] for r in map(json.loads, first.splitlines())}
    config = load_config(SMOKE, [])
    assert seeds == {"can-005/0": trial_seed(config, 0, 0), "mug-005/0": trial_seed(config, 1, 0)}
    capsys.readouterr()
    mixed = ["--config.objects=mug", "--config.poses_per_object=2"]
    assert evaluate.main([*args, *mixed]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "Traceback" not in err
    assert "objects 'can,mug' then, 'mug' now" in err
    assert log.read_text() == first
    assert evaluate.main([*args, "--objects", "mug", "--config.poses_per_object=2"]) == 0
    rows = {r["trial_id"]: r for r in map(json.loads, log.read_text().splitlines())}
    assert set(rows) == {"can-005/0", "mug-005/0", "mug-005/1"}
    assert rows["mug-005/1"]["seed"] == trial_seed(config, 1, 1) == seeds["mug-005/0"] + 1
