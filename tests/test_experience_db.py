"""The experience database (dgcmjax.experience.database, its command line dgcmjax.commands.experience_db) and exact descriptor retrieval (dgcmjax.experience.knn)."""

from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dgcmjax.commands.experience_db import main
from dgcmjax.experience import database
from dgcmjax.experience.database import SCHEMA_VERSION, ExperienceDB, ExperienceDBError
from dgcmjax.experience.database.rows import encode_group
from dgcmjax.experience.knn import DescriptorIndex
from dgcmjax.experience.record import Experience

S, D = 16, 8  # crop size and descriptor size of the test databases
FINGERPRINT = "model-test-1"
ROTATIONS = (0.0, -90.0, -45.0, 45.0, 90.0)
TESTS = Path(__file__).resolve().parent


# --------------------------------------------------------------------------- helpers


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def random_experience(
    rng: np.random.Generator,
    rotation_deg: float = 0.0,
    *,
    with_code: bool = True,
    with_image: bool = True,
    label: str | None = "mug",
) -> Experience:
    """An Experience of crop size S and descriptor size D with random arrays, valid as the
    database checks them: the ROI (at least 12 pixels) on the mask, the grasp within 2 cm of a
    ROI point, width within the hand's opening."""
    mask = rng.random((S, S)) > 0.3
    depth_crop = np.where(mask, rng.uniform(0.3, 1.5, (S, S)), 0).astype(np.float32)
    roi = mask & (rng.random((S, S)) > 0.7)
    K_crop = np.array([[20.0, 0, 8], [0, 20.0, 8], [0, 0, 1]])
    v, u = np.argwhere(roi)[0]
    point = depth_crop[v, u] * np.linalg.solve(K_crop, [u + 0.5, v + 0.5, 1.0])
    T = np.eye(4)
    T[:3, :3] = random_rotation(rng)
    T[:3, 3] = point + rng.uniform(-0.01, 0.01, 3)
    skips = None
    if with_code:
        skips = tuple(
            rng.standard_normal((S >> (i + 1), S >> (i + 1), 2 + i)).astype(np.float32)
            for i in range(3)
        )
    image = (None, None, None)
    if with_image:
        image = (
            rng.uniform(0.3, 1.5, (24, 32)).astype(np.float32),
            rng.random((24, 32)) > 0.5,
            np.array([[40.0, 0, 16], [0, 40.0, 12], [0, 0, 1]]),
        )
    return Experience(
        descriptor=np.tanh(rng.standard_normal(D)).astype(np.float32),
        normals=rng.standard_normal((S, S, 3)).astype(np.float32),
        vdnoc=rng.random((S, S, 3)).astype(np.float32),
        mask=mask,
        depth_crop=depth_crop,
        roi=roi,
        K_crop=K_crop,
        vdnoc_center=rng.standard_normal(3),
        vdnoc_extent=rng.uniform(0.05, 0.2, 3),
        T_cam_grasp=T,
        width=float(rng.uniform(0.01, 0.08)),
        rotation_deg=rotation_deg,
        code=np.tanh(rng.standard_normal(D)).astype(np.float32) if with_code else None,
        skips=skips,
        depth=image[0],
        image_mask=image[1],
        K=image[2],
        object_id=None if label is None else f"{label}_0",
        class_name=label,
        source="annotation" if label is None else f"trial:{rng.integers(1000)}",
    )


def random_group(
    rng: np.random.Generator, size: int = 5, label: str | None = "mug", with_code: bool = True
) -> list[Experience]:
    """A grasp's rows: the view as seen (with the full image) and size - 1 rotated duplicates."""
    rows = [random_experience(rng, 0.0, with_code=with_code, label=label)]
    rows += [
        random_experience(rng, r, with_code=with_code, with_image=False, label=label)
        for r in ROTATIONS[1:size]
    ]
    for row in rows[1:]:
        row.source, row.object_id = rows[0].source, rows[0].object_id
    return rows


def assert_same(a: Experience, b: Experience, ids: bool = True) -> None:
    """Every field equal, arrays with the same dtype and values (id and group when ``ids``)."""
    for field in dataclasses.fields(Experience):
        if field.name in ("id", "group") and not ids:
            continue
        x, y = getattr(a, field.name), getattr(b, field.name)
        if isinstance(x, tuple) or isinstance(y, tuple):
            assert isinstance(x, tuple) and isinstance(y, tuple), field.name
            assert len(x) == len(y), field.name
            pairs = list(zip(x, y, strict=True))
        else:
            pairs = [(x, y)]
        for u, v in pairs:
            if isinstance(u, np.ndarray) or isinstance(v, np.ndarray):
                assert isinstance(u, np.ndarray) and isinstance(v, np.ndarray), field.name
                assert u.dtype == v.dtype and np.array_equal(u, v), field.name
            else:
                assert u == v, field.name


def brute_force(x: np.ndarray, ids: np.ndarray, queries: np.ndarray, k: int):
    d = np.linalg.norm(x[None, :, :] - queries[:, None, :], axis=2)
    order = np.argsort(d, axis=1)[:, :k]
    return ids[order], np.take_along_axis(d, order, axis=1)


def assert_brute_force_result(got, x, ids, queries, k):
    """``got`` (ids, distances) is brute force's answer up to ties within float32 rounding.

    Shapes and dtypes match, the distances match, and every returned id, at every rank, lies at
    the brute-force distance of that rank (so ids differ only where distances tie).
    """
    got_ids, got_d = got
    want_ids, want_d = brute_force(x, ids, queries, k)
    assert got_ids.shape == got_d.shape == want_ids.shape
    assert got_ids.dtype == np.int64 and got_d.dtype == np.float32
    np.testing.assert_allclose(got_d, want_d, rtol=1e-5, atol=1e-6)
    position = {int(i): r for r, i in enumerate(ids)}
    rows = np.vectorize(position.__getitem__, otypes=[np.int64])(got_ids)
    true_d = np.linalg.norm(x[rows] - queries[:, None, :], axis=2)
    np.testing.assert_allclose(true_d, want_d, rtol=1e-5, atol=1e-6)
    assert all(len(set(r)) == len(r) for r in got_ids.tolist())


@pytest.fixture
def db(tmp_path):
    with ExperienceDB.create(tmp_path / "db", FINGERPRINT, D, S) as database:
        yield database


# --------------------------------------------------------------------------- DescriptorIndex


@pytest.mark.parametrize("quantise_min_rows", [0, 10**9], ids=["pruned", "exhaustive"])
def test_search_equals_brute_force_with_appends(quantise_min_rows):
    rng = np.random.default_rng(0)
    x = np.tanh(rng.standard_normal((3000, 24))).astype(np.float32)
    ids = rng.permutation(10**6)[:3000].astype(np.int64)
    index = DescriptorIndex(x[:1000], ids[:1000], quantise_min_rows=quantise_min_rows)
    queries = np.concatenate([np.tanh(rng.standard_normal((6, 24))), x[[5, 2500]]]).astype(
        np.float32
    )
    for n in (1000, 1001, 2200, 3000):
        if n > len(index):
            index.append(x[len(index) : n], ids[len(index) : n])
        for k in (1, 10, n + 5):
            got = index.search(queries, k)
            assert got[0].shape == (len(queries), min(k, n))
            assert_brute_force_result(got, x[:n], ids[:n], queries, k)
            if k == 10:  # no near ties among the nearest: the very same ids
                np.testing.assert_array_equal(got[0], brute_force(x[:n], ids[:n], queries, k)[0])
    assert len(index) == 3000


def test_search_stays_exact_for_rows_outside_the_grid():
    """Rows appended after the codes were built, far outside their range, are still found."""
    rng = np.random.default_rng(1)
    x = np.tanh(rng.standard_normal((2000, 16))).astype(np.float32)
    index = DescriptorIndex(x, np.arange(2000), quantise_min_rows=0)
    q = np.tanh(rng.standard_normal((3, 16))).astype(np.float32)
    index.search(q, 5)  # builds the codes
    far = (5.0 * rng.standard_normal((10, 16))).astype(np.float32)
    far[0] = q[1] + 1e-3  # the nearest row of query 1, outside the grid
    index.append(far, np.arange(2000, 2010))
    all_x, all_ids = np.concatenate([x, far]), np.arange(2010)
    got = index.search(q, 5)
    assert_brute_force_result(got, all_x, all_ids, q, 5)
    assert got[0][1, 0] == 2000


@pytest.mark.parametrize("data", ["scaled dimensions", "tight clusters", "integer ties"])
def test_pruned_search_is_exact_on_awkward_data(data):
    rng = np.random.default_rng(2)
    n, d = 1500, 40
    if data == "scaled dimensions":  # one grid step for dimensions of very different ranges
        x = rng.standard_normal((n, d)) * np.exp(rng.uniform(-3, 3, d))
    elif data == "tight clusters":
        x = np.repeat(rng.standard_normal((n // 10, d)), 10, axis=0)
        x += 1e-4 * rng.standard_normal((n, d))
    else:  # many exactly equal distances
        x = rng.integers(0, 3, (n, d)).astype(float)
    x = x.astype(np.float32)
    ids = np.arange(n) * 2
    index = DescriptorIndex(x, ids, quantise_min_rows=0)
    queries = (x[[3, 700, 1400]] + 1e-3 * rng.standard_normal((3, d))).astype(np.float32)
    for k in (1, 10, 150):
        assert_brute_force_result(index.search(queries, k), x, ids, queries, k)


def test_search_single_query_empty_index_and_bad_input():
    empty = DescriptorIndex(np.zeros((0, 4), np.float32), np.zeros(0, np.int64))
    ids, d = empty.search(np.zeros(4, np.float32), 3)
    assert ids.shape == d.shape == (1, 0) and len(empty) == 0
    empty.append(np.ones(4, np.float32), 7)
    ids, d = empty.search(np.zeros(4), 3)
    assert ids.tolist() == [[7]] and d[0, 0] == pytest.approx(2.0)
    with pytest.raises(ValueError, match="shape"):
        empty.search(np.zeros(5), 1)
    with pytest.raises(ValueError, match="finite"):
        empty.append(np.full(4, np.nan), 8)


# --------------------------------------------------------------------------- storing and loading


def test_round_trip_reproduces_every_field(db):
    rng = np.random.default_rng(2)
    group = random_group(rng)
    no_code = random_group(rng, size=2, label=None, with_code=False)
    empty_skips = random_group(rng, size=1)
    empty_skips[0].skips = ()
    stored = [group, no_code, empty_skips]
    for rows in stored:
        db.add_group(rows)
    loaded = db.get_many([r.id for rows in stored for r in rows])
    for original, back in zip([r for rows in stored for r in rows], loaded, strict=True):
        assert_same(original, back)
    assert loaded[len(group)].code is None and loaded[len(group)].skips is None
    assert loaded[len(group)].class_name is None and loaded[-1].skips == ()
    assert loaded[1].depth is None and loaded[0].depth is not None
    assert_same(db.get(group[2].id), group[2])


def test_groups_and_ids(db):
    rng = np.random.default_rng(3)
    first, second = random_group(rng), random_group(rng, size=3, label="can")
    ids1, ids2 = db.add_group(first), db.add_group(second)
    assert ids1 == [r.id for r in first] and ids2 == [r.id for r in second]
    assert all(r.group == ids1[0] for r in first) and all(r.group == ids2[0] for r in second)
    assert ids2[0] > ids1[-1] and len(set(ids1 + ids2)) == 8
    assert len(db) == 8
    groups = db.groups()
    assert [g.group for g in groups] == [ids1[0], ids2[0]]
    assert groups[1].ids == tuple(ids2) and groups[1].rotations == ROTATIONS[:3]
    assert groups[1].size == 3 and groups[1].class_name == "can"
    assert [e.id for e in db.get_many([ids2[1], ids1[0], ids2[1]])] == [ids2[1], ids1[0], ids2[1]]
    with pytest.raises(KeyError, match="999"):
        db.get(999)
    summary = db.summary()
    assert summary["classes"] == {"can": {"groups": 1, "rows": 3}, "mug": {"groups": 1, "rows": 5}}
    assert summary["sources"] == {"trial": 2} and summary["rows"] == 8


def test_knn_equals_brute_force_over_the_descriptors(db):
    rng = np.random.default_rng(4)
    for _ in range(6):
        db.add_group(random_group(rng))
    queries = np.tanh(rng.standard_normal((4, D))).astype(np.float32)
    ids, x = db.descriptors()
    assert x.shape == (30, D) and ids.tolist() == sorted(ids.tolist())
    assert_brute_force_result(db.knn(queries, k=7), x, ids, queries, 7)
    db.add_group(random_group(rng))  # the index takes in the new rows
    ids, x = db.descriptors()
    assert_brute_force_result(db.knn(queries, k=40), x, ids, queries, 40)


# --------------------------------------------------------------------------- refusals


def test_fingerprint_mismatch_names_both_and_the_fix(db):
    directory = db.path.parent
    with pytest.raises(ExperienceDBError) as e:
        ExperienceDB.open(directory, model_fingerprint="other-model")
    message = str(e.value)
    assert FINGERPRINT in message and "other-model" in message and str(directory) in message
    assert "use the model this database was built with, or build a new database" in message
    ExperienceDB.open(directory, model_fingerprint=FINGERPRINT).close()


def test_newer_schema_version_is_refused(db):
    db.close()
    with sqlite3.connect(db.path) as conn:
        conn.execute(
            "UPDATE meta SET value = ? WHERE key = 'schema_version'", (SCHEMA_VERSION + 1,)
        )
    with pytest.raises(ExperienceDBError, match="newer.*upgrade dgcmjax"):
        ExperienceDB.open(db.path.parent)


def test_missing_corrupt_and_foreign_files_are_refused(tmp_path):
    with pytest.raises(ExperienceDBError, match="does not exist"):
        ExperienceDB.open(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ExperienceDBError, match="missing"):
        ExperienceDB.open(tmp_path / "empty")
    garbage = tmp_path / "garbage"
    garbage.mkdir()
    (garbage / database.DB_FILE).write_bytes(b"this is no database " * 500)
    with pytest.raises(ExperienceDBError, match="corrupt.*build a new database") as e:
        ExperienceDB.open(garbage)
    assert str(garbage / database.DB_FILE) in str(e.value)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    with sqlite3.connect(foreign / database.DB_FILE) as conn:
        conn.execute("CREATE TABLE t (x)")
    with pytest.raises(ExperienceDBError, match="not an experience database"):
        ExperienceDB.open(foreign)
    with pytest.raises(ExperienceDBError, match="already exists"):
        ExperienceDB.create(foreign, FINGERPRINT, D, S)


def test_truncated_file_is_reported_as_corrupt(tmp_path):
    rng = np.random.default_rng(5)
    with ExperienceDB.create(tmp_path / "db", FINGERPRINT, D, S) as database:
        for _ in range(10):
            database.add_group(random_group(rng))
        path = database.path
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 3])
    with (
        pytest.raises(ExperienceDBError, match="corrupt|integrity"),
        ExperienceDB.open(path.parent) as database,
    ):
        database.check()
        database.get_many(range(1, 51))


def _mutations():
    def set_field(name, value):
        return lambda rows: setattr(rows[1], name, value)

    return {
        "normals shape": (set_field("normals", np.zeros((S, S, 4), np.float32)), "normals"),
        "descriptor size": (set_field("descriptor", np.zeros(D + 1, np.float32)), "descriptor"),
        "nan": (lambda rows: rows[2].vdnoc.__setitem__((0, 0, 0), np.nan), "NaN"),
        "first rotated": (lambda rows: setattr(rows[0], "rotation_deg", 45.0), "rotation_deg 0"),
        "not rigid": (lambda rows: rows[1].T_cam_grasp.__setitem__((0, 0), 2.0), "rigid"),
        "image on duplicate": (set_field("depth", np.zeros((4, 4), np.float32)), "first row only"),
        "other class": (set_field("class_name", "bowl"), "differs"),
        "skips without code": (set_field("code", None), "skips"),
        "negative width": (set_field("width", -0.01), "width"),
        # Rows that can never yield a grasp and labels that would print raw
        # terminal controls.
        "zero width": (set_field("width", 0.0), r"0 < width <= 0.135"),
        "wider than the hand": (set_field("width", 0.2), r"0 < width <= 0.135 \(the hand"),
        "grasp 50 m away": (
            lambda rows: rows[1].T_cam_grasp.__setitem__((2, 3), 50.0),
            "not on this view's object",
        ),
        "empty roi": (lambda rows: rows[1].roi.fill(False), "roi is empty"),
        "roi off the mask": (
            lambda rows: setattr(rows[1], "roi", rows[1].roi | ~rows[1].mask),
            "off the mask",
        ),
        "class with a newline": (set_field("class_name", "mug\nbowl"), "control characters"),
        "terminal escape": (set_field("object_id", "\x1b[2Jmug"), "control characters"),
    }


@pytest.mark.parametrize("case", list(_mutations()))
def test_invalid_groups_are_refused_and_nothing_is_stored(db, case):
    mutate, words = _mutations()[case]
    rows = random_group(np.random.default_rng(6))
    mutate(rows)
    with pytest.raises(ExperienceDBError, match=words) as e:
        db.add_group(rows)
    assert "nothing was stored" in str(e.value) and "row " in str(e.value)
    assert len(db) == 0 and all(r.id is None for r in rows)
    with pytest.raises(ExperienceDBError, match="at least one row"):
        db.add_group([])


def test_readonly_refuses_writes(db):
    db.add_group(random_group(np.random.default_rng(7)))
    with ExperienceDB.open(db.path.parent, readonly=True) as reader:
        assert len(reader) == 5
        with pytest.raises(ExperienceDBError, match="read-only"):
            reader.add_group(random_group(np.random.default_rng(8)))


# --------------------------------------------------------------------------- crashes and concurrency

_WRITER = """
import sys
import numpy as np
sys.path.insert(0, {tests!r})
from test_experience_db import random_group
from dgcmjax.experience.database import ExperienceDB
rng = np.random.default_rng(int(sys.argv[1]))
with ExperienceDB.open({directory!r}) as db:
    while True:
        ids = db.add_group(random_group(rng, size=int(rng.integers(1, 6))))
        print(ids[0], len(ids), flush=True)
"""


def start_writer(directory: Path, seed: int) -> subprocess.Popen:
    code = _WRITER.format(tests=str(TESTS), directory=str(directory))
    return subprocess.Popen(
        [sys.executable, "-c", code, str(seed)], stdout=subprocess.PIPE, text=True
    )


def test_groups_committed_before_a_sigkill_survive_intact(db):
    writer = start_writer(db.path.parent, seed=9)
    committed = {}
    try:
        while len(committed) < 8:
            line = writer.stdout.readline()
            assert line, "the writer died"
            group, size = map(int, line.split())
            committed[group] = size
    finally:
        writer.send_signal(signal.SIGKILL)
        writer.wait()
    assert writer.returncode == -signal.SIGKILL
    with ExperienceDB.open(db.path.parent) as after:
        after.check()  # PRAGMA integrity_check, and every group whole
        with sqlite3.connect(after.path) as conn:
            assert conn.execute("PRAGMA integrity_check").fetchall() == [("ok",)]
        groups = {g.group: g for g in after.groups()}
        assert set(committed) <= set(groups)
        for group, size in committed.items():
            rows = after.get_many(groups[group].ids)
            assert len(rows) == size == groups[group].size
            for row in rows:
                assert row.group == group and row.normals.shape == (S, S, 3)
                assert np.isfinite(row.descriptor).all() and np.isfinite(row.vdnoc).all()
                assert row.T_cam_grasp.shape == (4, 4) and row.mask.dtype == bool


def test_a_reader_sees_committed_groups_only_and_whole(db):
    rng = np.random.default_rng(10)
    with ExperienceDB.open(db.path.parent, readonly=True) as reader:
        assert len(reader) == 0 and reader.knn(np.zeros(D), 3)[0].shape == (1, 0)
        rows = random_group(rng)
        encoded = encode_group(rows, S, D)
        with db._write() as conn:  # a transaction held open: the reader must not see its rows
            db._insert_group(conn, [("uid", time.time(), e) for e in encoded])
            assert len(reader) == 0 and reader.groups() == []
        assert len(reader) == 5 and len(reader.groups()) == 1
        new = db.add_group(random_group(rng))
        ids, _ = reader.knn(rows[0].descriptor, k=20)
        assert set(new) <= set(ids[0].tolist()) and ids.shape == (1, 10)


def test_concurrent_reader_never_sees_a_partial_group(db):
    writer = start_writer(db.path.parent, seed=11)
    try:
        assert writer.stdout.readline()
        with ExperienceDB.open(db.path.parent, readonly=True) as reader:
            seen = 0
            deadline = time.monotonic() + 1.5
            while time.monotonic() < deadline:
                groups = reader.groups()
                assert all(len(g.ids) == g.size for g in groups)
                ids, _ = reader.knn(np.zeros(D), k=10**6)
                assert ids.shape[1] >= sum(g.size for g in groups)
                seen = max(seen, len(groups))
    finally:
        writer.send_signal(signal.SIGKILL)
        writer.wait()
    assert seen > 1


# --------------------------------------------------------------------------- export, import, CLI


def test_export_import_round_trip(db, tmp_path):
    rng = np.random.default_rng(12)
    originals = [random_group(rng), random_group(rng, size=2, label="can", with_code=False)]
    for rows in originals:
        db.add_group(rows)
    exported = db.export(tmp_path / "snapshot.sqlite")
    assert exported.is_file() and not list(tmp_path.glob("*.tmp-*"))
    with ExperienceDB.create(tmp_path / "fresh", FINGERPRINT, D, S) as fresh:
        fresh.add_group(random_group(rng, size=1, label="bowl"))  # ids differ from the source's
        assert fresh.import_file(exported) == 2
        assert fresh.import_file(exported) == 0  # groups already present are skipped
        groups = fresh.groups()
        assert [g.size for g in groups] == [1, 5, 2]
        for rows, g in zip(originals, groups[1:], strict=True):
            loaded = fresh.get_many(g.ids)
            assert all(r.group == g.group for r in loaded) and g.uid != ""
            for original, back in zip(rows, loaded, strict=True):
                assert_same(original, back, ids=False)
        fresh.check()
    with (
        ExperienceDB.create(tmp_path / "other", "another-model", D, S) as other,
        pytest.raises(ExperienceDBError, match="same model"),
    ):
        other.import_file(exported)


def test_outcomes_are_kept_through_export_and_import_and_validated(db, tmp_path):
    """A failed group reads back failed (get_many, groups, summary), an export and its import
    keep each group's outcome; an unknown outcome, or two in one group, stores nothing."""
    rng = np.random.default_rng(14)
    failed = random_group(rng)
    for row in failed:
        row.outcome = "failed"
    db.add_group(random_group(rng))
    db.add_group(failed)
    assert [g.outcome for g in db.groups()] == ["succeeded", "failed"]
    assert db.summary()["outcomes"] == {"succeeded": 1, "failed": 1}
    for original, back in zip(failed, db.get_many([r.id for r in failed]), strict=True):
        assert_same(original, back)
    with ExperienceDB.create(tmp_path / "fresh", FINGERPRINT, D, S) as fresh:
        assert fresh.import_file(db.export(tmp_path / "snapshot.sqlite")) == 2
        assert [g.outcome for g in fresh.groups()] == ["succeeded", "failed"]
        assert [r.outcome for r in fresh.get_many(fresh.groups()[1].ids)] == ["failed"] * 5
        fresh.check()
    for outcome, message in [("maybe", "outcome must be one of succeeded, failed"), (None, "")]:
        rows = random_group(rng)
        rows[0].outcome = "failed" if outcome is None else outcome
        message = message or "outcome 'succeeded' differs from the first row's"
        with pytest.raises(ExperienceDBError, match=message):
            db.add_group(rows)
    assert len(db.groups()) == 2


def test_cli_list_export_import(db, tmp_path, capsys):
    rng = np.random.default_rng(13)
    db.add_group(random_group(rng, label="mug"))
    db.add_group(random_group(rng, size=3, label="pitcher"))
    directory = str(db.path.parent)
    assert main(["list", directory]) == 0
    out = capsys.readouterr().out
    assert "mug" in out and "pitcher" in out and "total" in out and "-90,-45" in out
    assert main(["list", directory, "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert listed["summary"]["classes"]["pitcher"] == {"groups": 1, "rows": 3}
    assert len(listed["groups"]) == 2
    out_file = str(tmp_path / "out.sqlite")
    assert main(["export", directory, out_file]) == 0
    assert main(["import", out_file, str(tmp_path / "copy")]) == 0
    assert "imported 2 groups" in capsys.readouterr().out
    with ExperienceDB.open(tmp_path / "copy", model_fingerprint=FINGERPRINT) as copy:
        assert len(copy) == 8
    assert main(["list", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "does not exist" in err and "Traceback" not in err


def test_two_imports_racing_into_a_new_directory_share_one_database(db, tmp_path):
    """Two processes import the same export into a directory neither finds: both succeed, one
    database is made, each group once (the second import skips the uids the first brought)."""
    import subprocess
    import sys

    rng = np.random.default_rng(21)
    for _ in range(3):
        db.add_group(random_group(rng))
    exported = db.export(tmp_path / "share.sqlite")
    target = tmp_path / "new"
    command = [
        sys.executable,
        "-m",
        "dgcmjax.commands.experience_db",
        "import",
        str(exported),
        str(target),
    ]
    runs = [subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)]
    runs.append(
        subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    )
    outcomes = [(run.wait(timeout=120), *run.communicate()) for run in runs]
    assert [rc for rc, _, _ in outcomes] == [0, 0], outcomes
    with ExperienceDB.open(target, model_fingerprint=FINGERPRINT) as merged:
        assert len(merged.groups()) == 3 and len(merged) == len(db)


# --------------------------------------------------------------------------- bad rows, removal


def _craft(path: Path, sql: str, *params) -> None:
    """Change a stored database file behind the API's back (as a crafted export would)."""
    with sqlite3.connect(path) as conn:
        conn.execute(sql, params)
    conn.close()


CRAFTED = {
    "4-byte descriptor": ("UPDATE experiences SET descriptor = ? WHERE id = ?", b"\0\0\0\0"),
    "width -7": ("UPDATE experiences SET width = ? WHERE id = ?", -7.0),
}


@pytest.mark.parametrize("crafted", list(CRAFTED))
def test_import_validates_every_row_as_add_does(db, tmp_path, crafted):
    """A crafted export is refused row by row, naming the group and field, and
    the target keeps what it had; the export's valid groups alone import once it is fixed."""
    rng = np.random.default_rng(20)
    for _ in range(3):
        db.add_group(random_group(rng))
    exported = db.export(tmp_path / "crafted.sqlite")
    bad_group = db.groups()[1]
    sql, value = CRAFTED[crafted]
    _craft(exported, sql, value, bad_group.ids[2])
    with ExperienceDB.create(tmp_path / "target", FINGERPRINT, D, S) as target:
        target.add_group(random_group(rng, size=2, label="can"))
        with pytest.raises(ExperienceDBError) as e:
            target.import_file(exported)
        message = str(e.value)
        assert f"cannot import {exported}" in message and f"group {bad_group.group}" in message
        assert ("descriptor" if "descriptor" in crafted else "width") in message
        assert "nothing was imported" in message and "remove" in message
        assert [g.size for g in target.groups()] == [2] and len(target) == 2
        target.check()
    assert main(["import", str(exported), str(tmp_path / "target")]) == 2


def test_check_finds_bad_rows_and_remove_group_takes_them_out(db, capsys):
    """A row stored before imports were validated (4-byte descriptor, width -7) fails every
    query; check() names its group and the fix; removing the group restores retrieval, in this
    and in another process's open connection."""
    rng = np.random.default_rng(21)
    groups = [random_group(rng) for _ in range(3)]
    for rows in groups:
        db.add_group(rows)
    db.check()
    reader = ExperienceDB.open(db.path.parent, readonly=True)
    query = groups[0][0].descriptor
    assert set(reader.knn(query, k=15)[0][0].tolist()) == {r.id for g in groups for r in g}
    bad = groups[1][0].group
    _craft(db.path, "UPDATE experiences SET descriptor = ?, width = -7 WHERE id = ?", b"1234", bad)
    with pytest.raises(ExperienceDBError, match=re.escape(f"groups {[bad]}") + ".*remove"):
        db.knn(query, k=3)
    with pytest.raises(ExperienceDBError) as e:
        db.check()
    assert f"group {bad}" in str(e.value) and "descriptor of 4 bytes" in str(e.value)
    assert "python -m dgcmjax.commands.experience_db remove DIR GROUP" in str(e.value)
    directory = str(db.path.parent)
    assert main(["check", directory]) == 2
    assert f"group {bad}" in capsys.readouterr().err
    with pytest.raises(ExperienceDBError, match=f"row {bad + 1} belongs to group {bad}"):
        db.remove_group(bad + 1)
    with pytest.raises(ExperienceDBError, match="no group 999"):
        db.remove_group(999)
    assert db.remove_group(bad) == 5
    db.check()
    kept = {r.id for g in (groups[0], groups[2]) for r in g}
    assert set(db.knn(query, k=15)[0][0].tolist()) == kept
    assert set(reader.knn(query, k=15)[0][0].tolist()) == kept  # the reader's index reloaded
    with pytest.raises(ExperienceDBError, match="read-only"):
        reader.remove_group(groups[0][0].group)
    reader.close()
    # The command line: remove by group id, check says ok, list no longer shows it.
    assert main(["remove", directory, str(groups[2][0].group)]) == 0
    assert f"removed group {groups[2][0].group} (5 rows)" in capsys.readouterr().out
    assert main(["check", directory]) == 0 and "ok (1 groups" in capsys.readouterr().out
    assert main(["remove", directory, "999"]) == 2
    assert "no group 999" in capsys.readouterr().err
    assert [g.group for g in db.groups()] == [groups[0][0].group]
    new = db.add_group(random_group(rng))
    assert new[0] > max(r.id for g in groups for r in g)  # ids are never reused


def test_list_prints_control_characters_escaped(db, capsys):
    """A label stored with a newline and a terminal escape (before add refused them) is listed
    escaped, the table one line a group; --json keeps the exact text."""
    rows = random_group(np.random.default_rng(22))
    db.add_group(rows)
    name = "mug\n\x1b[31mred"
    _craft(db.path, "UPDATE experiences SET class_name = ?", name)
    assert main(["list", str(db.path.parent)]) == 0
    out = capsys.readouterr().out
    assert "\x1b" not in out and "\\x1b[31mred" in out and "mug\\nred" not in out
    assert "mug\\n\\x1b[31mred" in out
    assert main(["list", str(db.path.parent), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["groups"][0]["class_name"] == name


# --------------------------------------------------------------------------- races, media, disks

_FIRST_WRITER = """
import sys, time
import numpy as np
sys.path.insert(0, {tests!r})
from test_experience_db import D, FINGERPRINT, S, random_group
from dgcmjax.experience.database import ExperienceDB
seed, start = int(sys.argv[1]), float(sys.argv[2])
for k, directory in enumerate(sys.argv[3:]):
    while time.time() < start + 0.3 * k:  # both processes reach open_or_create together
        pass
    with ExperienceDB.open_or_create(directory, FINGERPRINT, D, S) as db:
        db.add_group(random_group(np.random.default_rng(seed + k)))
print("ok", flush=True)
"""


def test_first_writers_racing_on_a_new_database_both_store_their_grasp(tmp_path):
    """Two processes open_or_create one new directory at the same instant (five
    directories, a race each): both succeed and both grasps are stored."""
    directories = [str(tmp_path / f"race{k}") for k in range(5)]
    code = _FIRST_WRITER.format(tests=str(TESTS))
    start = time.time() + 2.0  # after both interpreters have imported numpy and the database
    writers = [
        subprocess.Popen(
            [sys.executable, "-c", code, str(seed), repr(start), *directories],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for seed in (100, 200)
    ]
    outputs = [w.communicate(timeout=120) for w in writers]
    for w, (out, err) in zip(writers, outputs, strict=True):
        assert w.returncode == 0 and out.strip() == "ok", err
    for directory in directories:
        with ExperienceDB.open(directory, FINGERPRINT) as db:
            assert [g.size for g in db.groups()] == [5, 5]
            db.check()
        assert not list(Path(directory).glob("*.tmp-*"))


_READONLY_READER = """
import os, sys
import numpy as np
from dgcmjax.experience.database import ExperienceDB, ExperienceDBError

def use(directory):
    with ExperienceDB.open(directory, model_fingerprint={fingerprint!r}) as db:
        ids, _ = db.knn(np.zeros({dim}, np.float32), k=100)
        rows = db.get_many(ids[0])
        print("read", len(db), len(db.groups()), len(rows), db.readonly)
        try:
            db.remove_group(rows[0].group)
        except ExperienceDBError as e:
            print("refused", e)

if os.geteuid() == 0:  # root writes anywhere: read as nobody, for whom the copy is read-only
    use(sys.argv[2])  # first, on a writable copy: every lazy import done while root may read
    print("as nobody")
    os.setgid(65534)
    os.setuid(65534)
try:
    use(sys.argv[1])
except ExperienceDBError as e:
    print("error", e)
"""


def _read_only_copy(source: Path, files: list[str]) -> Path:
    """A copy of ``files`` of the database directory ``source`` in a fresh directory of /tmp
    (traversable by every user), the directory and files then made read-only."""
    import shutil
    import tempfile

    outer = Path(tempfile.mkdtemp(prefix="dgcm-ro-"))
    outer.chmod(0o755)
    copy = outer / "db"
    copy.mkdir()
    for name in files:
        shutil.copy2(source / name, copy / name)
        (copy / name).chmod(0o444)
    copy.chmod(0o555)
    return copy


def _read_as_other_user(copy: Path, writable_copy: Path) -> str:
    """What :data:`_READONLY_READER` prints for ``copy`` as a user who cannot write it."""
    code = _READONLY_READER.format(fingerprint=FINGERPRINT, dim=D)
    result = subprocess.run(
        [sys.executable, "-c", code, str(copy), str(writable_copy)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    return result.stdout.split("as nobody\n")[-1]


@pytest.mark.parametrize("copied", ["closed", "open writer (-wal, -shm)", "-wal without -shm"])
def test_a_database_on_a_read_only_medium_opens_read_only(db, tmp_path, copied):
    """A database copied to a directory this process cannot write opens
    read-only and answers queries; writes are refused saying why. A copy whose WAL holds commits
    but lacks its -shm cannot be read without losing them: a clear error instead."""
    import shutil

    rng = np.random.default_rng(30)
    for _ in range(3):
        db.add_group(random_group(rng))
    directory = db.path.parent
    if copied == "closed":
        db.close()
        files = [database.DB_FILE]
    else:  # the writer's connection is open: its commits sit in the -wal file
        files = [database.DB_FILE, f"{database.DB_FILE}-wal", f"{database.DB_FILE}-shm"]
        assert (directory / files[1]).stat().st_size > 0
        if copied == "-wal without -shm":
            files = files[:2]
    copy = _read_only_copy(directory, files)
    writable_copy = tmp_path / "writable"
    shutil.copytree(directory, writable_copy)
    try:
        out = _read_as_other_user(copy, writable_copy)
    finally:
        copy.chmod(0o755)
        shutil.rmtree(copy.parent)
    if copied == "-wal without -shm":
        assert out.startswith("error") and "holds commits" in out and "copy the directory" in out
        return
    lines = out.splitlines()
    assert lines[0] == "read 15 3 15 True"
    assert lines[1].startswith("refused") and "cannot write it or its directory" in lines[1]


@pytest.mark.parametrize("fault", ["sqlite full", "fsync ENOSPC"])
def test_export_to_a_full_disk_names_the_output_and_keeps_the_old_export(
    db, tmp_path, monkeypatch, capsys, fault
):
    """A full disk while exporting is reported against the output file and
    its disk, never the source; no temporary file is left and an earlier export is untouched."""
    import errno

    rng = np.random.default_rng(31)
    db.add_group(random_group(rng))
    out = tmp_path / "exports" / "snapshot.sqlite"
    db.export(out)
    before = out.read_bytes()
    for _ in range(20):
        db.add_group(random_group(rng))
    if fault == "sqlite full":  # SQLite's own SQLITE_FULL, as a full disk raises it
        connect = sqlite3.connect

        def small_target(target, *args, **kwargs):
            conn = connect(target, *args, **kwargs)
            if ".tmp-" in str(target):
                conn.execute("PRAGMA max_page_count = 8")
            return conn

        monkeypatch.setattr(sqlite3, "connect", small_target)
    else:

        def fsync(fd):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        monkeypatch.setattr(os, "fsync", fsync)
    with pytest.raises(ExperienceDBError) as e:
        db.export(out)
    message = str(e.value)
    assert f"cannot write the export {out}" in message
    assert f"the disk holding {out.parent} is full" in message
    assert f"the database {db.path} is unchanged" in message
    assert out.read_bytes() == before and sorted(p.name for p in out.parent.iterdir()) == [out.name]
    assert main(["export", str(db.path.parent), str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: cannot write the export") and "Traceback" not in err
    monkeypatch.undo()
    db.check()
    assert len(db) == 105


def test_a_full_disk_while_adding_stores_nothing_of_the_group_and_says_so(db):
    """SQLITE_FULL in add_group (the file may not grow: as on a full disk) is an error naming
    the disk; the group is rolled back whole and the database stays usable."""
    rng = np.random.default_rng(32)
    db.add_group(random_group(rng))
    pages = db._conn.execute("PRAGMA page_count").fetchone()[0]
    db._conn.execute(f"PRAGMA max_page_count = {pages}")
    with pytest.raises(ExperienceDBError, match="the disk holding .* is full.*nothing"):
        for _ in range(50):  # until the pages in hand are used up
            db.add_group(random_group(rng))
    stored = len(db)
    assert stored % 5 == 0 and all(len(g.ids) == g.size for g in db.groups())
    db._conn.execute("PRAGMA max_page_count = 1073741823")
    db.add_group(random_group(rng))
    db.check()
    assert len(db) == stored + 5
