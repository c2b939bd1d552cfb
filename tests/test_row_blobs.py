"""Rows' arrays blobs (dgcmjax.experience.database.npz) against numpy's own npz reader and writer,
and databases whose rows were written by ``np.savez_compressed`` (before the direct writer)."""

import io
import sqlite3
import zipfile

import numpy as np
import pytest
from test_experience_db import FINGERPRINT, D, S, assert_same, random_group

from dgcmjax.experience.database import ExperienceDB, ExperienceDBError
from dgcmjax.experience.database.npz import read_npz, write_npz


def _arrays(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Arrays of every kind a row holds, and a few more (0-d, empty, Fortran order, int8)."""
    return {
        "skips_count": np.int64(3),
        "normals": rng.standard_normal((8, 8, 3)).astype(np.float32),
        "mask": rng.random((8, 8)) > 0.5,
        "K_crop": rng.standard_normal((3, 3)),
        "fortran": np.asfortranarray(rng.standard_normal((4, 5)).astype(np.float32)),
        "empty": np.zeros((0, 3), np.float32),
        "small": np.arange(-3, 4, dtype=np.int8),
        "zeros": np.zeros((64, 64), np.float32),
    }


def _savez_compressed(arrays: dict[str, np.ndarray]) -> bytes:
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    return buffer.getvalue()


def _np_load(blob: bytes) -> dict[str, np.ndarray]:
    with np.load(io.BytesIO(blob), allow_pickle=False) as z:
        return {name: z[name] for name in z.files}


def _assert_same_arrays(got: dict, want: dict) -> None:
    assert list(got) == list(want)
    for name, a in want.items():
        b = got[name]
        assert b.dtype == a.dtype and b.shape == a.shape and np.array_equal(a, b), name
        assert b.flags.writeable and b.flags.owndata, name


@pytest.mark.parametrize("writer", [write_npz, _savez_compressed], ids=["direct", "savez"])
def test_read_npz_gives_what_np_load_gives(writer):
    arrays = _arrays(np.random.default_rng(0))
    blob = writer(arrays)
    _assert_same_arrays(read_npz(blob), _np_load(blob))
    _assert_same_arrays(read_npz(blob), {k: np.asarray(v) for k, v in arrays.items()})
    skipped = read_npz(blob, skip=("normals", "zeros"))
    assert set(skipped) == set(arrays) - {"normals", "zeros"}


def test_the_direct_writer_is_a_plain_npz_deflated_at_level_one():
    blob = write_npz(_arrays(np.random.default_rng(1)))
    with zipfile.ZipFile(io.BytesIO(blob)) as z:
        assert z.testzip() is None
        assert {i.compress_type for i in z.infolist()} == {zipfile.ZIP_DEFLATED}
    big = {"zeros": np.zeros((256, 256), np.float32)}
    assert len(write_npz(big)) < 0.02 * big["zeros"].nbytes


@pytest.mark.parametrize("writer", [write_npz, _savez_compressed], ids=["direct", "savez"])
def test_damaged_blobs_are_refused(writer):
    blob = bytearray(writer(_arrays(np.random.default_rng(2))))
    data = blob.find(b"NUMPY") + 200  # inside the first member's (deflated) data
    for damaged in (bytes(blob[:-30]), bytes(blob[: len(blob) // 2]), b"", b"PK\x05\x06"):
        with pytest.raises(ValueError):
            read_npz(damaged)
    flipped = bytearray(blob)
    flipped[data] ^= 0xFF
    with pytest.raises(ValueError):
        read_npz(bytes(flipped))
    with pytest.raises(ValueError, match="bytes"):
        read_npz("not bytes")  # type: ignore[arg-type]
    pickled = io.BytesIO()
    np.savez_compressed(pickled, objects=np.array([{"a": 1}], dtype=object))
    with pytest.raises(ValueError, match="objects"):
        read_npz(pickled.getvalue())


def test_rows_written_by_savez_compressed_still_read(tmp_path):
    """A database whose rows hold ``np.savez_compressed`` blobs (all of them before the direct
    writer) reads back every field, beside rows written now."""
    rng = np.random.default_rng(3)
    with ExperienceDB.create(tmp_path / "db", FINGERPRINT, D, S) as db:
        old, new = random_group(rng), random_group(rng)
        db.add_group(old)
        db.add_group(new)
        ids = [r.id for r in old]
    conn = sqlite3.connect(tmp_path / "db" / "experiences.sqlite")
    for row_id, blob in conn.execute(f"SELECT id, arrays FROM experiences WHERE id <= {ids[-1]}"):
        conn.execute(
            "UPDATE experiences SET arrays = ? WHERE id = ?",
            (_savez_compressed(_np_load(blob)), row_id),
        )
    conn.commit()
    conn.close()
    with ExperienceDB.open(tmp_path / "db") as db:
        for want, got in zip(old + new, db.get_many([r.id for r in old + new]), strict=True):
            assert_same(got, want)
        db.check()  # every row decodes and validates


def test_a_damaged_row_names_its_group_and_the_fix(tmp_path):
    rng = np.random.default_rng(4)
    with ExperienceDB.create(tmp_path / "db", FINGERPRINT, D, S) as db:
        ids = db.add_group(random_group(rng))
        conn = db._conn
        blob = conn.execute("SELECT arrays FROM experiences WHERE id = ?", (ids[1],)).fetchone()[0]
        conn.execute("UPDATE experiences SET arrays = ? WHERE id = ?", (blob[:-40], ids[1]))
        with pytest.raises(ExperienceDBError, match=rf"row {ids[1]} \(group {ids[0]}\)"):
            db.get_many([ids[1]])
