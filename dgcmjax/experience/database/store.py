"""The experience database directory, :class:`ExperienceDB` (the package docstring says how it
is laid out, kept durable and shared between processes)."""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import os
import sqlite3
import time
import uuid
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dgcmjax.experience.database.errors import (
    FIX_CORRUPT,
    AlreadyExistsError,
    ExperienceDBError,
    fix_rows,
)
from dgcmjax.experience.database.files import (
    DB_FILE,
    INSERT_ROW,
    ROW_COLUMNS,
    SCHEMA_VERSION,
    check_fingerprint,
    check_schema,
    connect,
    db_file,
    explain,
    file_meta,
    fsync_path,
    initialise,
    publish,
    read_meta,
    remove_files,
    sqlite_errors,
    writable,
)
from dgcmjax.experience.database.rows import EncodedRow, decode_row, encode_group
from dgcmjax.experience.knn import DescriptorIndex
from dgcmjax.experience.record import Experience

_SQL_CHUNK = 500  # ids per "IN (...)" query
_UNLABELLED = "(unlabelled)"

_REMOVALS = "removed_groups"  # meta key: how many groups were ever removed (index reloads)


@dataclasses.dataclass(frozen=True)
class GroupInfo:
    """One stored grasp (a group of rows), without its arrays.

    Attributes:
        group: id of the group's first row (the view as seen).
        ids: ids of its rows, ascending (the first is ``group``).
        rotations: ``rotation_deg`` of each row, in the order of ``ids`` (degrees).
        size: number of rows the group was written with (equals ``len(ids)``).
        width: grasp opening of the first row (metres).
        object_id, class_name: labels, or None.
        source: where it came from ("annotation", "trial:<id>", ...).
        created: when it was stored (Unix seconds).
        uid: random hex id of the group, kept across export and import.
    """

    group: int
    ids: tuple[int, ...]
    rotations: tuple[float, ...]
    size: int
    width: float
    object_id: str | None
    class_name: str | None
    source: str
    created: float
    uid: str


def _groups_from(records: list[tuple]) -> list[GroupInfo]:
    """GroupInfos from ``(group_id, group_size, group_uid, id, rotation_deg, width, object_id,
    class_name, source, created)`` records in id order."""
    rows: dict[int, list[tuple]] = {}
    for record in records:
        rows.setdefault(record[0], []).append(record)
    out = []
    for group, members in rows.items():
        _, size, uid, _, _, width, object_id, class_name, source, created = members[0]
        out.append(
            GroupInfo(
                group=group,
                ids=tuple(m[3] for m in members),
                rotations=tuple(m[4] for m in members),
                size=size,
                width=width,
                object_id=object_id,
                class_name=class_name,
                source=source,
                created=created,
                uid=uid,
            )
        )
    return out


class ExperienceDB:
    """An experience database directory (see the module docstring); use as a context manager.

    Make one with :meth:`create`, open one with :meth:`open`. A connection belongs to the thread
    that opened it; open one per process (or thread) that reads or writes.
    """

    def __init__(
        self, conn: sqlite3.Connection, path: Path, meta: dict[str, str], readonly: bool
    ) -> None:
        """Use :meth:`create` or :meth:`open`."""
        self._conn = conn
        self.path = path  # the database file, DIR/experiences.sqlite
        self.readonly = readonly
        self.schema_version = int(meta["schema_version"])
        self.model_fingerprint = meta["model_fingerprint"]
        self.descriptor_dim = int(meta["descriptor_dim"])
        self.crop_size = int(meta["crop_size"])
        self.created = float(meta.get("created", "nan"))  # Unix seconds
        self._index: DescriptorIndex | None = None
        self._indexed_to = 0  # the largest id in the index
        self._indexed_removals = 0  # meta's removal count when the index was built
        self._read_only_reason = "open it with readonly=False"

    # ------------------------------------------------------------------ opening and closing

    @classmethod
    def create(
        cls,
        directory: str | os.PathLike,
        model_fingerprint: str,
        descriptor_dim: int,
        crop_size: int,
    ) -> ExperienceDB:
        """Make a new, empty database in ``directory`` (created if absent) and open it.

        Args:
            directory: where ``experiences.sqlite`` goes; it must not hold one already.
            model_fingerprint: identifies the model whose encoders make the descriptors.
            descriptor_dim: D, the size of descriptors and codes.
            crop_size: S, the side of the crops in pixels.
        """
        if not (isinstance(model_fingerprint, str) and model_fingerprint):
            raise ExperienceDBError("model_fingerprint must be a non-empty string")
        if descriptor_dim < 1 or crop_size < 1:
            raise ExperienceDBError(
                f"descriptor_dim and crop_size must be positive, got {descriptor_dim}, {crop_size}"
            )
        directory = Path(directory)
        path = directory / DB_FILE
        try:
            directory.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise ExperienceDBError(
                f"cannot create the database directory {directory} ({e}): choose a directory "
                "this process may write"
            ) from e
        if path.exists():
            raise AlreadyExistsError(f"{path} already exists: open it with ExperienceDB.open")
        meta = {
            "schema_version": str(SCHEMA_VERSION),
            "model_fingerprint": model_fingerprint,
            "descriptor_dim": str(int(descriptor_dim)),
            "crop_size": str(int(crop_size)),
            "created": repr(time.time()),
        }
        tmp = directory / f"{DB_FILE}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        try:
            with sqlite_errors(path):
                initialise(tmp, meta)
            publish(tmp, path)
        except OSError as e:
            raise ExperienceDBError(
                f"cannot create {path} ({e}): check that {directory} is writable and its disk "
                "has space"
            ) from e
        finally:
            remove_files(tmp)
        return cls.open(directory, model_fingerprint)

    @classmethod
    def open(
        cls,
        directory: str | os.PathLike,
        model_fingerprint: str | None = None,
        readonly: bool = False,
    ) -> ExperienceDB:
        """Open the database in ``directory``.

        Args:
            directory: a directory made by :meth:`create`.
            model_fingerprint: when given, it must equal the database's (ExperienceDBError
                otherwise, naming both).
            readonly: open without write access (add_group, import_file and remove_group then
                refuse). A database this process cannot write (:func:`writable`: a read-only
                medium, a directory or file without write permission) opens read-only whatever
                is asked.
        """
        path = db_file(Path(directory))
        forced = not readonly and not writable(path)
        readonly = readonly or forced
        conn = connect(path, readonly)
        try:
            meta = read_meta(conn, path)
            check_schema(meta, path)
            check_fingerprint(meta, path, model_fingerprint)
        except BaseException:
            conn.close()
            raise
        db = cls(conn, path, meta, readonly)
        db._read_only_reason = (
            "this process cannot write it or its directory (a read-only medium, or permissions): "
            "copy the directory somewhere writable to add or remove grasps"
            if forced
            else "open it with readonly=False"
        )
        return db

    @classmethod
    def open_or_create(
        cls,
        directory: str | os.PathLike,
        model_fingerprint: str,
        descriptor_dim: int,
        crop_size: int,
    ) -> ExperienceDB:
        """:meth:`open` the database in ``directory`` (it must be the model's), or
        :meth:`create` it there when there is none yet.

        Safe for first writers racing on a new directory: a process that finds the database
        made by another between its look and its create opens that one.
        """
        if not (Path(directory) / DB_FILE).exists():
            try:
                return cls.create(directory, model_fingerprint, descriptor_dim, crop_size)
            except AlreadyExistsError:
                pass  # another process created it first: open theirs
        return cls.open(directory, model_fingerprint)

    def close(self) -> None:
        """Close the connection (idempotent)."""
        self._conn.close()
        self._index = None

    def __enter__(self) -> ExperienceDB:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return (
            f"ExperienceDB({str(self.path.parent)!r}, model {self.model_fingerprint!r}, "
            f"D={self.descriptor_dim}, S={self.crop_size})"
        )

    # ------------------------------------------------------------------ transactions

    @contextlib.contextmanager
    def _read(self) -> Iterator[sqlite3.Connection]:
        """A read transaction: one consistent snapshot for everything inside."""
        with sqlite_errors(self.path):
            self._conn.execute("BEGIN")
            try:
                yield self._conn
            finally:
                if self._conn.in_transaction:  # (an error may have ended it already)
                    self._conn.execute("COMMIT")

    @contextlib.contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        """A write transaction (the write lock is taken at once); rolled back on any error."""
        if self.readonly:
            raise ExperienceDBError(f"{self.path} is open read-only: {self._read_only_reason}")
        with sqlite_errors(self.path):
            self._conn.execute("BEGIN IMMEDIATE")
            try:
                yield self._conn
            except BaseException:
                if self._conn.in_transaction:
                    self._conn.execute("ROLLBACK")
                raise
            self._conn.execute("COMMIT")

    # ------------------------------------------------------------------ writing

    def add_group(self, rows: Sequence[Experience]) -> list[int]:
        """Store one grasp: the view as seen (``rows[0]``, rotation 0) and its rotated duplicates.

        All rows are validated first (shapes against this database's crop_size and
        descriptor_dim, finite values, a rigid ``T_cam_grasp``, the same labels on every row) and
        then written in one transaction. Sets ``id`` and ``group`` on the given objects.

        Returns:
            The new rows' ids, in the order of ``rows``; the first is the group id.
        """
        encoded = encode_group(rows, self.crop_size, self.descriptor_dim)
        uid, now = uuid.uuid4().hex, time.time()
        with self._write() as conn:
            ids = self._insert_group(conn, [(uid, now, e) for e in encoded])
        for row, row_id in zip(rows, ids, strict=True):
            row.id, row.group = row_id, ids[0]
        return ids

    @staticmethod
    def _insert_group(
        conn: sqlite3.Connection, rows: list[tuple[str, float, EncodedRow]]
    ) -> list[int]:
        """Insert (uid, created, encoded) rows as one group inside the caller's transaction."""
        ids: list[int] = []
        for uid, created, e in rows:
            values = (ids[0] if ids else 0, len(rows), uid, *e[:5], created, *e[5:])
            ids.append(conn.execute(INSERT_ROW, values).lastrowid)
        conn.execute("UPDATE experiences SET group_id = ? WHERE id = ?", (ids[0], ids[0]))
        return ids

    def import_file(self, path: str | os.PathLike) -> int:
        """Merge the groups of an exported file (or another database directory) into this one.

        The file must have this database's model fingerprint, descriptor_dim and crop_size.
        Every row is validated as :meth:`add_group` validates it (ExperienceDBError naming the
        group, row and field). Rows get new ids (groups keep their rows together, in order);
        groups whose uid is already here (imported before) are skipped. One transaction: all or
        nothing.

        Returns:
            The number of groups imported.
        """
        path = Path(path)
        meta = file_meta(path)
        self._check_compatible(meta, path)
        source = connect(db_file(path) if path.is_dir() else path, readonly=True)
        try:
            with self._write() as conn, sqlite_errors(path):
                have = {
                    uid for (uid,) in conn.execute("SELECT DISTINCT group_uid FROM experiences")
                }
                groups = source.execute(f"SELECT {ROW_COLUMNS} FROM experiences ORDER BY id")
                return sum(
                    self._import_group(conn, g, path)
                    for g in _by_group(groups)
                    if g[0][3] not in have
                )
        finally:
            source.close()

    def _check_compatible(self, meta: dict[str, str], path: Path) -> None:
        """ExperienceDBError unless the file ``path`` (its ``meta``) was built like this one."""
        mine = (self.model_fingerprint, self.descriptor_dim, self.crop_size)
        theirs = (meta["model_fingerprint"], int(meta["descriptor_dim"]), int(meta["crop_size"]))
        if mine != theirs:
            raise ExperienceDBError(
                f"cannot import {path}: it holds (model fingerprint, descriptor_dim, crop_size) "
                f"{theirs}, this database {self.path} {mine}: import only files built with the "
                "same model"
            )

    def _import_group(self, conn: sqlite3.Connection, records: list[tuple], path: Path) -> int:
        """Validate and insert one group of the file ``path`` (``SELECT {ROW_COLUMNS}`` records)."""
        uid, created = records[0][3], records[0][9]
        try:
            rows = _checked_group(records, self.crop_size, self.descriptor_dim, path)
        except ExperienceDBError as e:
            raise ExperienceDBError(
                f"cannot import {path}: {e}; nothing was imported. Remove the group from the "
                "database it was exported from (python -m dgcmjax.commands.experience_db remove "
                "DIR GROUP) and export it again"
            ) from e
        self._insert_group(conn, [(uid, created, e) for e in rows])
        return 1

    def remove_group(self, group: int) -> int:
        """Delete one stored grasp: every row of the group whose first row has id ``group``.

        One transaction; ids are never reused; readers' k-NN indexes reload on their next query.

        Returns:
            The number of rows removed.

        Raises:
            ExperienceDBError: no such group (naming the group a row id belongs to, if any).
        """
        group = int(group)
        with self._write() as conn:
            removed = conn.execute("DELETE FROM experiences WHERE group_id = ?", (group,)).rowcount
            if removed == 0:
                owner = conn.execute(
                    "SELECT group_id FROM experiences WHERE id = ?", (group,)
                ).fetchone()
                hint = (
                    f"row {group} belongs to group {owner[0]}: remove group {owner[0]}"
                    if owner
                    else "list the groups with python -m dgcmjax.commands.experience_db list DIR"
                )
                raise ExperienceDBError(f"{self.path} has no group {group}: {hint}")
            conn.execute(
                "INSERT INTO meta (key, value) VALUES (?, '1') ON CONFLICT (key) "
                "DO UPDATE SET value = CAST(value AS INTEGER) + 1",
                (_REMOVALS,),
            )
        self._index = None
        return int(removed)

    # ------------------------------------------------------------------ reading

    def __len__(self) -> int:
        """Number of rows (groups x their duplicates)."""
        with self._read() as conn:
            return conn.execute("SELECT count(*) FROM experiences").fetchone()[0]

    def get(self, row_id: int) -> Experience:
        """The row with this id (KeyError if there is none)."""
        return self.get_many([row_id])[0]

    def get_many(self, ids: Sequence[int] | np.ndarray) -> list[Experience]:
        """The rows with these ids, in the given order (KeyError naming missing ids)."""
        wanted = [int(i) for i in np.asarray(ids, dtype=np.int64).ravel()]
        unique = sorted(set(wanted))
        found: dict[int, tuple] = {}
        with self._read() as conn:
            for start in range(0, len(unique), _SQL_CHUNK):
                chunk = unique[start : start + _SQL_CHUNK]
                marks = ",".join("?" * len(chunk))
                for record in conn.execute(
                    f"SELECT {ROW_COLUMNS} FROM experiences WHERE id IN ({marks})", chunk
                ):
                    found[record[0]] = record
        missing = [i for i in unique if i not in found]
        if missing:
            raise KeyError(f"no experience with id {missing[:10]} in {self.path}")
        return [decode_row(found[i], self.descriptor_dim, self.path) for i in wanted]

    def groups(self) -> list[GroupInfo]:
        """Every stored grasp, by ascending group id (no arrays are loaded)."""
        with self._read() as conn:
            records = conn.execute(
                "SELECT group_id, group_size, group_uid, id, rotation_deg, width, object_id, "
                "class_name, source, created FROM experiences ORDER BY id"
            ).fetchall()
        return _groups_from(records)

    def descriptors(self) -> tuple[np.ndarray, np.ndarray]:
        """(ids (N,) int64 ascending, descriptors (N, D) float32) of all rows."""
        return self._descriptors_after(0)

    def _descriptors_after(self, last_id: int) -> tuple[np.ndarray, np.ndarray]:
        with self._read() as conn:
            records = conn.execute(
                "SELECT id, descriptor FROM experiences WHERE id > ? ORDER BY id", (last_id,)
            ).fetchall()
        ids = np.fromiter((r[0] for r in records), dtype=np.int64, count=len(records))
        size = 4 * self.descriptor_dim
        wrong = [r[0] for r in records if not isinstance(r[1], bytes) or len(r[1]) != size]
        if wrong:
            with self._read() as conn:
                marks = ",".join("?" * len(wrong[:10]))
                groups = sorted(
                    g
                    for (g,) in conn.execute(
                        f"SELECT DISTINCT group_id FROM experiences WHERE id IN ({marks})",
                        wrong[:10],
                    )
                )
            raise ExperienceDBError(
                f"{self.path} has {len(wrong)} rows whose descriptors are not {size} bytes "
                f"(rows {wrong[:10]}, groups {groups}): "
                f"{fix_rows()}, or {FIX_CORRUPT}"
            )
        blob = b"".join(r[1] for r in records)
        matrix = (
            np.frombuffer(blob, dtype="<f4").astype(np.float32).reshape(-1, self.descriptor_dim)
        )
        return ids, matrix

    def knn(self, query: np.ndarray, k: int = 10) -> tuple[np.ndarray, np.ndarray]:
        """Exact k nearest rows by Euclidean descriptor distance (see DescriptorIndex.search).

        Args:
            query: (D,) or (Q, D) descriptors.
            k: neighbours per query, clipped to the number of rows.

        Returns:
            ids (Q, k) int64 and distances (Q, k) float32, nearest first. Rows committed by any
            process up to this call are included.
        """
        return self._refreshed_index().search(query, k)

    def _refreshed_index(self) -> DescriptorIndex:
        """The in-memory index, loading only the rows added since the last call (all of them
        again after a removal by any process)."""
        with self._read() as conn:
            top = conn.execute("SELECT coalesce(max(id), 0) FROM experiences").fetchone()[0]
            removals = conn.execute(
                "SELECT coalesce(max(CAST(value AS INTEGER)), 0) FROM meta WHERE key = ?",
                (_REMOVALS,),
            ).fetchone()[0]
        if removals != self._indexed_removals:
            self._index, self._indexed_to, self._indexed_removals = None, 0, removals
        if self._index is None or top > self._indexed_to:
            ids, matrix = self._descriptors_after(self._indexed_to)
            if self._index is None:
                self._index = DescriptorIndex(matrix, ids, copy=False)
            else:
                self._index.append(matrix, ids)
            self._indexed_to = int(ids[-1]) if len(ids) else self._indexed_to
        return self._index

    def summary(self, groups: list[GroupInfo] | None = None) -> dict[str, Any]:
        """Totals of ``groups`` (default: all): rows, groups, per class ``{"groups", "rows"}``,
        groups per source kind.

        A source's kind is its text before the first ':' ("trial:17" counts as "trial");
        unlabelled groups count under "(unlabelled)".
        """
        groups = self.groups() if groups is None else groups
        classes: dict[str, dict[str, int]] = {}
        sources: dict[str, int] = {}
        for g in groups:
            entry = classes.setdefault(g.class_name or _UNLABELLED, {"groups": 0, "rows": 0})
            entry["groups"] += 1
            entry["rows"] += len(g.ids)
            kind = g.source.split(":", 1)[0]
            sources[kind] = sources.get(kind, 0) + 1
        return {
            "path": str(self.path),
            "model_fingerprint": self.model_fingerprint,
            "descriptor_dim": self.descriptor_dim,
            "crop_size": self.crop_size,
            "schema_version": self.schema_version,
            "created": self.created,
            "groups": len(groups),
            "rows": sum(len(g.ids) for g in groups),
            "classes": dict(sorted(classes.items())),
            "sources": dict(sorted(sources.items())),
        }

    def check(self) -> None:
        """ExperienceDBError unless SQLite's integrity check passes, every group is whole and
        every row passes :meth:`add_group`'s validation (the message names the bad groups, why,
        and how to remove them)."""
        with self._read() as conn:
            result = conn.execute("PRAGMA integrity_check").fetchall()
            broken = conn.execute(
                "SELECT group_id FROM experiences GROUP BY group_id "
                "HAVING count(*) != max(group_size) OR min(id) != group_id LIMIT 10"
            ).fetchall()
            if result != [("ok",)]:
                problems = "; ".join(r[0] for r in result[:5])
                raise ExperienceDBError(
                    f"{self.path} fails its integrity check ({problems}): {FIX_CORRUPT}"
                )
            if broken:
                raise ExperienceDBError(
                    f"{self.path} has incomplete groups {[b[0] for b in broken]}: {fix_rows()}, "
                    f"or {FIX_CORRUPT}"
                )
            invalid: list[str] = []
            count = 0
            records = conn.execute(f"SELECT {ROW_COLUMNS} FROM experiences ORDER BY id")
            for group in _by_group(records):
                try:
                    _checked_group(group, self.crop_size, self.descriptor_dim, self.path)
                except ExperienceDBError as e:
                    count += 1
                    if len(invalid) < 5:
                        invalid.append(str(e))
        if invalid:
            raise ExperienceDBError(
                f"{self.path} holds {count} groups that fail validation: "
                + "; ".join(invalid)
                + f": {fix_rows()}"
            )

    # ------------------------------------------------------------------ export

    def export(self, path: str | os.PathLike) -> Path:
        """Write a consistent single-file snapshot of the database to ``path`` atomically.

        The copy (SQLite's online backup, rollback journal instead of WAL) appears complete or
        not at all: written to a temporary file beside ``path``, flushed, then renamed over it.
        Errors name what failed: the source (a corrupt database) or the output (its directory,
        its disk full); on any failure no temporary file is left and an older ``path`` is kept.
        """
        path = Path(path)
        tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            target = sqlite3.connect(tmp, isolation_level=None)
            try:
                self._conn.backup(target)
                target.execute("PRAGMA journal_mode = DELETE")
            finally:
                target.close()
            fsync_path(tmp)
            os.replace(tmp, path)
            fsync_path(path.parent)
        except sqlite3.Error as e:
            if "not a database" in str(e) or "malformed" in str(e):
                raise ExperienceDBError(explain(self.path, e)) from e
            raise ExperienceDBError(_export_failure(path, self.path, e)) from e
        except OSError as e:
            raise ExperienceDBError(_export_failure(path, self.path, e)) from e
        finally:
            remove_files(tmp)
        return path


def _export_failure(path: Path, source: Path, error: Exception) -> str:
    """The message of an export to ``path`` that failed writing it (``error``)."""
    full = "disk is full" in str(error) or getattr(error, "errno", None) == errno.ENOSPC
    fix = (
        f"the disk holding {path.parent} is full: free space there or export to another disk"
        if full
        else f"check that {path.parent} exists or can be made, and is writable"
    )
    return (
        f"cannot write the export {path} ({error}): {fix}; the database {source} is unchanged "
        "and no partial export was left"
    )


def _checked_group(records: list[tuple], crop_size: int, dim: int, path: Path) -> list[EncodedRow]:
    """A stored group (``SELECT {ROW_COLUMNS}`` records of ``path``) decoded and validated as
    :meth:`ExperienceDB.add_group` validates a new one; ExperienceDBError naming the group."""
    group, size = records[0][1], records[0][2]
    if len(records) != size:
        raise ExperienceDBError(
            f"group {group} has {len(records)} of its {size} rows (the file is corrupt)"
        )
    rows = [decode_row(r, dim, path) for r in records]
    try:
        return encode_group(rows, crop_size, dim, outcome=f"group {group} is invalid")
    except ExperienceDBError as e:
        raise ExperienceDBError(f"group {group}: {e}") from e


def _by_group(records: Iterator[tuple]) -> Iterator[list[tuple]]:
    """Consecutive ``SELECT {ROW_COLUMNS}`` records (in id order) bundled by group id."""
    current: list[tuple] = []
    for record in records:
        if current and record[1] != current[0][1]:
            yield current
            current = []
        current.append(record)
    if current:
        yield current
