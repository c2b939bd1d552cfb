"""Learning from failures: the matching rule (dgcmjax.experience.failures), failed rows kept out of
transfer retrieval, the failure-aware method wrapper (robot.failure_aware), ``remember --outcome
failed`` and the schema 1 database's migration."""

from __future__ import annotations

import json
import sqlite3
import time
import uuid

import numpy as np
import pytest
from conftest import BUNDLED_MODEL
from test_experience_db import FINGERPRINT, D, S, random_group

from dgcmjax.commands import experience_db, propose, remember
from dgcmjax.experience.database import ExperienceDB
from dgcmjax.experience.database.rows import encode_group
from dgcmjax.experience.failures import (
    MATCH_ANGLE_DEG,
    MATCH_DISTANCE_M,
    FailureMemory,
    matches,
    neighbouring,
    rejected,
)
from dgcmjax.experience.offline import render_views
from dgcmjax.experience.proposer import GraspProposer
from dgcmjax.experience.record import roll_about
from dgcmjax.experience.transfer import GraspProposal
from dgcmjax.network.loading import load_model, model_fingerprint
from render.camera import HSR_HEAD
from render.objects import make_procedural
from robot.baselines import Candidate
from robot.failure_aware import FailureAware
from robot.observation import Observation, Proposals
from robot.segmentation import Segmentation

FLIP = np.diag([-1.0, -1.0, 1.0, 1.0])  # 180 degrees about the approach: the fingers swapped


def pose(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def turned(T: np.ndarray, axis, degrees: float) -> np.ndarray:
    """``T`` turned by ``degrees`` about a gripper-frame ``axis`` (its origin kept)."""
    out = T.copy()
    out[:3, :3] = T[:3, :3] @ roll_about(np.asarray(axis, float), np.deg2rad(degrees))
    return out


# --------------------------------------------------------------------------- the matching rule


def test_matching_rule_against_hand_built_poses():
    """Inside and outside 1.5 cm and 20 degrees, in every direction; the finger swap (180
    degrees about the approach) is the same grasp, a reversed approach is not."""
    assert (MATCH_DISTANCE_M, MATCH_ANGLE_DEG) == (0.015, 20.0)
    failure = pose(roll_about(np.array([0.3, -1.0, 0.2]), 2.0), [0.05, -0.1, 0.8])
    for direction in np.eye(3):
        near, far = failure.copy(), failure.copy()
        near[:3, 3] += 0.014 * direction
        far[:3, 3] += 0.016 * direction
        assert matches(near, failure) and not matches(far, failure)
        assert matches(turned(failure, direction, 19.0), failure)
        assert not matches(turned(failure, direction, 21.0), failure)
    swapped = failure @ FLIP
    assert matches(swapped, failure) and matches(turned(swapped, [0, 1, 0], 15.0), failure)
    assert not matches(turned(failure, [1, 0, 0], 180.0), failure)  # approach from the other side
    assert not matches(turned(failure, [0, 0, 1], 90.0), failure)  # closing across the other way
    # The stated bounds are parameters: a looser match takes what the default turns away.
    assert matches(turned(failure, [0, 0, 1], 30.0), failure, angle_deg=35.0)
    far = failure.copy()
    far[:3, 3] += [0.0, 0.03, 0.0]
    assert rejected([failure, far, swapped], [failure]) == [True, False, True]
    assert rejected([failure], []) == [False]


def test_only_failures_in_the_neighbourhood_count():
    """A carried failure whose view lies beyond the descriptor distance is left out."""
    near = GraspProposal(pose(np.eye(3), [0, 0, 0.5]), 0.05, 0.5, distance=0.4)
    far = GraspProposal(pose(np.eye(3), [0, 0, 0.6]), 0.05, 0.3, distance=1.3)
    kept = neighbouring([near, far], max_distance=0.9)
    assert len(kept) == 1 and np.array_equal(kept[0], near.T_cam_grasp)


# --------------------------------------------------------------------------- retrieval


def failed(rows):
    for row in rows:
        row.outcome = "failed"
    return rows


def test_failed_rows_are_never_returned_by_transfer_retrieval(tmp_path):
    """knn and the proposer's retrieval return successes only, however near a failure lies, also
    for rows added after the index was built; knn_failures returns the failures only."""
    rng = np.random.default_rng(3)
    with ExperienceDB.create(tmp_path / "db", FINGERPRINT, D, S) as db:
        success = db.add_group(random_group(rng))
        query = random_group(rng)
        bad = failed(random_group(rng))
        for row in bad:
            row.descriptor = query[0].descriptor.copy()  # the failure is the query's own view
        assert db.knn(query[0].descriptor, k=50)[0].size == 5  # the index is built here
        failure = db.add_group(bad)
        later = db.add_group(random_group(rng))
        ids, _ = db.knn(query[0].descriptor, k=50)
        assert sorted(ids[0].tolist()) == sorted(success + later)
        assert all(e.outcome == "succeeded" for e in db.get_many(ids[0]))
        found, distances, rows = GraspProposer(None, db, k=50).retrieve(query[0].descriptor)
        assert sorted(found.tolist()) == sorted(success + later)
        assert all(e.outcome == "succeeded" for e in rows)
        ids, distances = db.knn_failures(query[0].descriptor, k=50)
        assert sorted(ids[0].tolist()) == failure and distances[0, 0] == 0.0
        assert (db.count("failed"), db.count("succeeded")) == (5, 10)


# --------------------------------------------------------------------------- with the model


@pytest.fixture(scope="module")
def can_views():
    return render_views([make_procedural("can", 5, seed=0)], views=2, seed=4)[0]


def observation_of(view) -> Observation:
    """A method's input for a rendered view (the wrapper reads the depth, mask and K only)."""
    segmentation = Segmentation(
        view.mask, np.array([0.0, 0.0, -1.0, 1.0]), np.zeros((0, 3)), 0, 1, 0, ()
    )
    return Observation(view.depth, HSR_HEAD.K, segmentation)


class FixedMethod:
    """A method that proposes the same candidates every time (the wrapper's input)."""

    name = "fixed"

    def __init__(self, candidates: list[Candidate]) -> None:
        self.candidates = candidates
        self.outcomes: list[tuple[str, bool]] = []

    def record_outcome(self, proposer: str, success: bool) -> None:
        self.outcomes.append((proposer, success))

    def propose(self, observation, rng) -> Proposals:
        return Proposals(list(self.candidates), 0.5, {"propose": 1.0}, "fixed")


def test_a_stored_failure_rejects_its_own_grasp_and_keeps_a_distant_one(tmp_path, can_views):
    """The failure's grasp carried onto its own view (the decoder and transfer of any success)
    lands within the match of the executed grasp: the identical candidate goes last, one 4 cm
    along the closing axis stays first; with no failure stored nothing moves."""
    model = load_model(BUNDLED_MODEL)
    view = can_views[0]
    cfg = model.config
    directory = tmp_path / "db"
    db = ExperienceDB.create(
        directory, model_fingerprint(BUNDLED_MODEL), cfg.descriptor_dim, cfg.crop_size
    )
    distant = view.T_cam_grasp.copy()
    distant[:3, 3] += 0.04 * view.T_cam_grasp[:3, 0]
    same = Candidate(view.T_cam_grasp, view.width, 0.9, kind="top")
    other = Candidate(distant, view.width, 0.5, kind="top")
    inner = FixedMethod([same, other])
    camera = np.eye(4)
    wrapped = FailureAware(inner, FailureMemory(model, db), camera_pose=lambda: camera)
    untouched = wrapped.propose(observation_of(view), np.random.default_rng(0))
    assert [c.score for c in untouched.candidates] == [0.9, 0.5] and wrapped.last_rejected == 0
    db.add_group(failed(view.experience_group(model)))
    memory = FailureMemory(model, db)
    carried = memory.carried(view.depth, view.mask, HSR_HEAD.K)
    assert carried, "the failure's grasp was not carried onto its own view"
    assert memory.rejected([view.T_cam_grasp, distant], carried) == [True, False]
    proposals = wrapped.propose(observation_of(view), np.random.default_rng(0))
    assert [c.score for c in proposals.candidates] == [0.5, 0.9] and wrapped.last_rejected == 1
    assert proposals.source == "fixed" and "failures" in proposals.timings_ms
    assert wrapped.last_T_world_camera is camera and wrapped.name == "fixed"
    wrapped.record_outcome("fixed", False)
    assert inner.outcomes == [("fixed", False)]
    # Transfer never carries the failure as a grasp to try.
    assert GraspProposer(model, db).propose(view.depth, view.mask, HSR_HEAD.K).proposals == []
    db.close()


def view_files(directory, view, db) -> list[str]:
    """The view's depth, mask and grasp written to files in ``directory`` (depth.npy, mask.npy,
    grasp.json), and the model, database, image and intrinsics flags that name them."""
    np.save(directory / "depth.npy", view.depth)
    np.save(directory / "mask.npy", view.mask)
    grasp = {"T_cam_grasp": view.T_cam_grasp.tolist(), "width": view.width}
    (directory / "grasp.json").write_text(json.dumps(grasp))
    K = HSR_HEAD
    return [
        *("--model", str(BUNDLED_MODEL), "--db", str(db)),
        *("--depth", str(directory / "depth.npy"), "--mask", str(directory / "mask.npy")),
        *("--intrinsics", f"{K.fx},{K.fy},{K.cx},{K.cy}"),
    ]


def test_remember_outcome_failed_round_trip_through_the_cli(tmp_path, can_views, capsys):
    """remember --outcome failed stores a failed group: list shows it, transfer retrieval skips
    it, export and import keep it failed; the default stays succeeded; a bad outcome exits 2."""
    view = can_views[1]
    db = tmp_path / "db"
    query = view_files(tmp_path, view, db)
    args = [*query, "--grasp", str(tmp_path / "grasp.json"), "--class-name", "can"]
    assert remember.main([*args, "--outcome", "failed"]) == 0
    assert "failed" in capsys.readouterr().out
    assert remember.main(args) == 0
    capsys.readouterr()
    assert experience_db.main(["list", str(db), "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert [g["outcome"] for g in listed["groups"]] == ["failed", "succeeded"]
    assert listed["summary"]["outcomes"] == {"succeeded": 1, "failed": 1}
    assert experience_db.main(["list", str(db)]) == 0
    assert "outcomes (groups): succeeded 1, failed 1" in capsys.readouterr().out
    out = tmp_path / "export.sqlite"
    assert experience_db.main(["export", str(db), str(out)]) == 0
    assert experience_db.main(["import", str(out), str(tmp_path / "copy")]) == 0
    with ExperienceDB.open(tmp_path / "copy") as copy:
        assert [g.outcome for g in copy.groups()] == ["failed", "succeeded"]
        failures = copy.get_many(copy.groups()[0].ids)
        np.testing.assert_array_equal(failures[0].T_cam_grasp, view.T_cam_grasp)
        ids, _ = copy.knn(failures[0].descriptor, k=20)
        assert set(ids[0].tolist()) == set(copy.groups()[1].ids)
    with pytest.raises(SystemExit) as e:
        remember.main([*args, "--outcome", "maybe"])
    assert e.value.code == 2 and "invalid choice" in capsys.readouterr().err


def test_propose_lists_a_grasp_that_repeats_a_stored_failure_last_and_marks_it(
    tmp_path, can_views, capsys
):
    """The propose command: with the view's grasp stored as a success, its proposal is first and
    unmarked; once the same grasp on the same view is also stored as failed, that proposal is
    marked ``repeats_failure`` and listed behind every other."""
    view = can_views[1]
    db, out = tmp_path / "db", tmp_path / "grasps.json"
    query = view_files(tmp_path, view, db)
    store = [*query, "--grasp", str(tmp_path / "grasp.json"), "--class-name", "can"]

    def repeated_grasp() -> list[bool]:
        assert propose.main([*query, "--json", str(out)]) == 0
        grasps = json.loads(out.read_text())["grasps"]
        near = [
            np.linalg.norm(np.asarray(g["T_cam_grasp"])[:3, 3] - view.T_cam_grasp[:3, 3]) < 0.01
            for g in grasps
        ]
        assert any(near), "the stored grasp was not proposed back on its own view"
        flags = [g["repeats_failure"] for g in grasps]
        assert flags == sorted(flags)  # the repeats come last
        return [f for f, n in zip(flags, near, strict=True) if n]

    assert remember.main(store) == 0
    assert not any(repeated_grasp())
    assert remember.main([*store, "--outcome", "failed"]) == 0
    assert all(repeated_grasp())
    capsys.readouterr()


# --------------------------------------------------------------------------- schema 1

SCHEMA_1 = (  # the tables as dgcmjax wrote them before outcomes were kept
    "CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)",
    """CREATE TABLE experiences (
        id INTEGER PRIMARY KEY AUTOINCREMENT, group_id INTEGER NOT NULL,
        group_size INTEGER NOT NULL, group_uid TEXT NOT NULL, rotation_deg REAL NOT NULL,
        width REAL NOT NULL, object_id TEXT, class_name TEXT, source TEXT NOT NULL,
        created REAL NOT NULL, descriptor BLOB NOT NULL, arrays BLOB NOT NULL)""",
    "CREATE INDEX experiences_group ON experiences (group_id)",
    "CREATE INDEX experiences_uid ON experiences (group_uid)",
)


def schema_1_database(directory, groups) -> None:
    """A database directory written through the schema 1 tables, holding ``groups``."""
    directory.mkdir()
    conn = sqlite3.connect(directory / "experiences.sqlite", isolation_level=None)
    conn.execute("PRAGMA journal_mode = WAL")
    for statement in SCHEMA_1:
        conn.execute(statement)
    meta = {"schema_version": "1", "model_fingerprint": FINGERPRINT}
    meta |= {"descriptor_dim": str(D), "crop_size": str(S), "created": repr(time.time())}
    conn.executemany("INSERT INTO meta VALUES (?, ?)", meta.items())
    for rows in groups:
        uid, first = uuid.uuid4().hex, None
        for e in encode_group(rows, S, D):
            cursor = conn.execute(
                "INSERT INTO experiences (group_id, group_size, group_uid, rotation_deg, width, "
                "object_id, class_name, source, created, descriptor, arrays) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (first or 0, len(rows), uid, *e[:5], time.time(), e.descriptor, e.arrays),
            )
            first = first or cursor.lastrowid
        conn.execute("UPDATE experiences SET group_id = ? WHERE id = ?", (first, first))
    conn.close()


def test_a_schema_1_database_reads_as_successes_and_migrates_on_open(tmp_path):
    """Read-only it reads as all successes and stays schema 1; opened writable it is migrated
    (schema 2, every old row a success, its rows unchanged) and takes a failed group; an export
    of the old file imports as successes."""
    rng = np.random.default_rng(5)
    groups = [random_group(rng), random_group(rng, size=3, label="can")]
    old = tmp_path / "old"
    schema_1_database(old, groups)
    with ExperienceDB.open(old, readonly=True) as db:
        assert db.schema_version == 1
        assert [g.outcome for g in db.groups()] == ["succeeded", "succeeded"]
        assert db.knn(groups[0][0].descriptor, k=3)[0][0, 0] == 1
        assert db.count("failed") == 0 and db.knn_failures(groups[0][0].descriptor)[0].size == 0
        db.check()
    with ExperienceDB.create(tmp_path / "merged", FINGERPRINT, D, S) as merged:
        assert merged.import_file(old) == 2
        assert [g.outcome for g in merged.groups()] == ["succeeded", "succeeded"]
    with ExperienceDB.open(old) as db:
        assert db.schema_version == 2
        stored = db.get_many(range(1, 9))
        assert [e.outcome for e in stored] == ["succeeded"] * 8
        np.testing.assert_array_equal(stored[5].T_cam_grasp, groups[1][0].T_cam_grasp)
        db.add_group(failed(random_group(rng)))
        assert [g.outcome for g in db.groups()] == ["succeeded", "succeeded", "failed"]
        db.check()
    with sqlite3.connect(old / "experiences.sqlite") as conn:
        version = conn.execute("SELECT value FROM meta WHERE key = 'schema_version'").fetchone()
    conn.close()
    assert version == ("2",)
    with ExperienceDB.open(old) as db:  # opening again leaves a migrated file as it is
        assert db.schema_version == 2 and len(db) == 13
