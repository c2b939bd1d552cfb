"""The experience database's SQLite file: schema, connections, meta checks, atomic creation.

WAL journal with ``synchronous=FULL`` (a commit survives a SIGKILL or a power cut); a file
this process cannot write opens read-only (:func:`connect`); a new file is written aside and
linked into place, never over an existing one (:func:`publish`).
"""

from __future__ import annotations

import contextlib
import os
import sqlite3
from collections.abc import Iterator
from pathlib import Path

from dgcmjax.experience.database.errors import FIX_CORRUPT, AlreadyExistsError, ExperienceDBError

SCHEMA_VERSION = 2  # 2: the outcome column (1: every row a success)
OUTCOMES = ("succeeded", "failed")  # a row's outcome: a grasp that held, or one that did not
DB_FILE = "experiences.sqlite"
BUSY_TIMEOUT_S = 30.0  # how long a writer waits for another writer's transaction

_SCHEMA = (
    "CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL)",
    """CREATE TABLE experiences (
        id INTEGER PRIMARY KEY AUTOINCREMENT,  -- AUTOINCREMENT: ids are never reused
        group_id INTEGER NOT NULL,
        group_size INTEGER NOT NULL,
        group_uid TEXT NOT NULL,
        rotation_deg REAL NOT NULL,
        width REAL NOT NULL,
        object_id TEXT,
        class_name TEXT,
        source TEXT NOT NULL,
        created REAL NOT NULL,
        descriptor BLOB NOT NULL,
        arrays BLOB NOT NULL,
        outcome TEXT NOT NULL DEFAULT 'succeeded'
    )""",
    "CREATE INDEX experiences_group ON experiences (group_id)",
    "CREATE INDEX experiences_uid ON experiences (group_uid)",
)
STORED_COLUMNS = (
    "group_size, group_uid, rotation_deg, width, object_id, class_name, source, created, "
    "descriptor, arrays, outcome"
)
INSERT_ROW = (
    f"INSERT INTO experiences (group_id, {STORED_COLUMNS}) "
    "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)"
)
_ADD_OUTCOME = "ALTER TABLE experiences ADD COLUMN outcome TEXT NOT NULL DEFAULT 'succeeded'"


def outcome_column(conn: sqlite3.Connection) -> str:
    """The SQL of a row's outcome on ``conn``: its ``outcome`` column, or ``'succeeded'`` in a
    schema 1 file (made before outcomes were kept, every row a success) opened read-only."""
    names = {row[1] for row in conn.execute("PRAGMA table_info(experiences)")}
    return "outcome" if "outcome" in names else "'succeeded'"


def row_columns(conn: sqlite3.Connection) -> str:
    """The columns of one decoded row (``decode_row``'s record) on ``conn``, of either schema."""
    stored = STORED_COLUMNS.removesuffix("outcome")
    return f"id, group_id, {stored}{outcome_column(conn)} AS outcome"


def migrate(conn: sqlite3.Connection, path: Path) -> None:
    """Bring a writable schema 1 file to :data:`SCHEMA_VERSION` in one transaction: the outcome
    column added, every older row a success (its grasp was stored because it held)."""
    with sqlite_errors(path):
        conn.execute("BEGIN IMMEDIATE")
        try:
            version = conn.execute("SELECT value FROM meta WHERE key = 'schema_version'")
            if int(version.fetchone()[0]) == 1:
                if outcome_column(conn) != "outcome":
                    conn.execute(_ADD_OUTCOME)
                conn.execute(
                    "UPDATE meta SET value = ? WHERE key = 'schema_version'", (str(SCHEMA_VERSION),)
                )
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        conn.execute("COMMIT")


def explain(path: Path, error: sqlite3.Error) -> str:
    """A message for an sqlite error on ``path`` that says what to do."""
    text = str(error)
    if "disk is full" in text:
        return (
            f"the disk holding {path} is full ({text}): free space on it and retry; nothing of "
            "the interrupted write was stored"
        )
    if "not a database" in text or "malformed" in text:
        return f"{path} is corrupt or not an SQLite database ({text}): {FIX_CORRUPT}"
    if "locked" in text or "busy" in text:
        return (
            f"{path} stayed locked by another writer for {BUSY_TIMEOUT_S:.0f} s ({text}): "
            "retry when that process has finished"
        )
    if "unable to open" in text or "readonly" in text:
        return f"cannot open {path} ({text}): check that it exists and its permissions"
    return f"{path}: {text}"


@contextlib.contextmanager
def sqlite_errors(path: Path) -> Iterator[None]:
    """Turn sqlite errors into ExperienceDBError messages that name ``path`` and the fix."""
    try:
        yield
    except sqlite3.Error as e:
        raise ExperienceDBError(explain(path, e)) from e


def writable(path: Path) -> bool:
    """Whether this process may write the database file ``path`` and create files beside it
    (SQLite's ``-wal`` and ``-shm``): False on a read-only medium or without permission."""
    return os.access(path.parent, os.W_OK) and os.access(path, os.W_OK)


def _open(path: Path, query: str | None) -> sqlite3.Connection:
    """A connection (autocommit: transactions are explicit) that has read the schema; ``query``:
    None (read-write, synchronous=FULL) or a URI query (``mode=ro``, ``immutable=1``)."""
    if query is None:
        conn = sqlite3.connect(path, timeout=BUSY_TIMEOUT_S, isolation_level=None)
    else:
        uri = f"{path.resolve().as_uri()}?{query}"
        conn = sqlite3.connect(uri, uri=True, timeout=BUSY_TIMEOUT_S, isolation_level=None)
    try:
        # FULL: a commit is on disk when add_group returns (WAL alone survives a SIGKILL).
        conn.execute("PRAGMA synchronous = FULL" if query is None else "PRAGMA query_only = 1")
        conn.execute("SELECT count(*) FROM sqlite_master").fetchone()  # fails on a non-database
    except BaseException:
        conn.close()
        raise
    return conn


def connect(path: Path, readonly: bool) -> sqlite3.Connection:
    """A connection to ``path``: read-write (WAL, synchronous=FULL) or read-only.

    Read-only: SQLite's ``mode=ro``, which sees other processes' commits. Where the directory is
    not writable, a WAL database can be read that way only when its ``-shm`` file is there; without
    it the file is opened ``immutable`` (nothing can be writing it), unless a ``-wal`` file holds
    commits the main file lacks, which an immutable reader would miss: that is an error.
    """
    with sqlite_errors(path):
        if not readonly:
            return _open(path, None)
        try:
            return _open(path, "mode=ro")
        except sqlite3.OperationalError as e:
            if writable(path) or ("readonly" not in str(e) and "unable to open" not in str(e)):
                raise
            wal = Path(f"{path}-wal")
            if wal.is_file() and wal.stat().st_size > 0:
                raise ExperienceDBError(
                    f"cannot read {path} read-only: its {wal.name} holds commits that need a "
                    f"{path.name}-shm beside it, and the directory is not writable ({e}): copy "
                    "the directory (all three files) somewhere writable and open the copy"
                ) from e
            return _open(path, "immutable=1")


def read_meta(conn: sqlite3.Connection, path: Path) -> dict[str, str]:
    """The ``meta`` table; ExperienceDBError when the file is not an experience database."""
    try:
        return dict(conn.execute("SELECT key, value FROM meta").fetchall())
    except sqlite3.OperationalError as e:
        if "no such table" in str(e):
            raise ExperienceDBError(
                f"{path} is an SQLite file but not an experience database (no meta table): "
                "point to a directory made by ExperienceDB.create, or build a new database"
            ) from e
        raise ExperienceDBError(explain(path, e)) from e
    except sqlite3.Error as e:
        raise ExperienceDBError(explain(path, e)) from e


def check_schema(meta: dict[str, str], path: Path) -> None:
    """ExperienceDBError unless ``meta`` is a complete one of a schema this code reads."""
    missing = {"schema_version", "model_fingerprint", "descriptor_dim", "crop_size"} - set(meta)
    if missing:
        raise ExperienceDBError(f"{path} lacks meta {sorted(missing)}: {FIX_CORRUPT}")
    version = int(meta["schema_version"])
    if version > SCHEMA_VERSION:
        raise ExperienceDBError(
            f"{path} has schema version {version}, newer than this dgcmjax reads "
            f"({SCHEMA_VERSION}): upgrade dgcmjax to open it"
        )
    if version < 1:
        raise ExperienceDBError(f"{path} has an unknown schema version {version}: {FIX_CORRUPT}")


def check_fingerprint(meta: dict[str, str], path: Path, fingerprint: str | None) -> None:
    """ExperienceDBError unless ``fingerprint`` is None or the database's own."""
    stored = meta["model_fingerprint"]
    if fingerprint is not None and fingerprint != stored:
        raise ExperienceDBError(
            f"{path} was built with model fingerprint {stored!r}, but the model in use has "
            f"{fingerprint!r}: use the model this database was built with, or build a new "
            "database (ExperienceDB.create) for this model"
        )


def db_file(directory: Path) -> Path:
    """``directory/experiences.sqlite``; ExperienceDBError when it is not there."""
    if not directory.is_dir():
        raise ExperienceDBError(
            f"no experience database at {directory}: the directory does not exist; create one "
            "with ExperienceDB.create(dir, model_fingerprint, descriptor_dim, crop_size)"
        )
    path = directory / DB_FILE
    if not path.is_file():
        raise ExperienceDBError(
            f"no experience database at {directory}: {DB_FILE} is missing; create one with "
            "ExperienceDB.create(dir, model_fingerprint, descriptor_dim, crop_size)"
        )
    return path


def fsync_path(path: Path) -> None:
    """Flush a file (or a directory's entries) to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def remove_files(path: Path) -> None:
    """Delete an SQLite file with its -wal and -shm companions, if present."""
    for p in (path, Path(f"{path}-wal"), Path(f"{path}-shm"), Path(f"{path}-journal")):
        p.unlink(missing_ok=True)


def initialise(path: Path, meta: dict[str, str]) -> None:
    """Write a new, empty database with ``meta`` to ``path`` (which must not exist)."""
    conn = sqlite3.connect(path, isolation_level=None)
    try:
        conn.execute("PRAGMA journal_mode = WAL")  # persistent: recorded in the file
        conn.execute("BEGIN")
        for statement in _SCHEMA:
            conn.execute(statement)
        conn.executemany("INSERT INTO meta (key, value) VALUES (?, ?)", meta.items())
        conn.execute("COMMIT")
    finally:
        conn.close()  # the last connection: checkpoints and removes the -wal file
    fsync_path(path)


def publish(tmp: Path, path: Path) -> None:
    """Move a finished file into place without ever replacing an existing ``path``."""
    exists = AlreadyExistsError(f"{path} already exists: open it with ExperienceDB.open")
    try:
        os.link(tmp, path)
    except FileExistsError as e:
        raise exists from e
    except OSError:  # a file system without hard links: a rename, after a last look
        if path.exists():
            raise exists from None
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    fsync_path(path.parent)


def file_meta(path: Path) -> dict[str, str]:
    """Meta of a database file (an export, or the file of a database directory), checked."""
    path = db_file(path) if path.is_dir() else path
    if not path.is_file():
        raise ExperienceDBError(f"{path} does not exist: give an exported database file")
    conn = connect(path, readonly=True)
    try:
        meta = read_meta(conn, path)
    finally:
        conn.close()
    check_schema(meta, path)
    return meta


def file_counts(path: Path) -> tuple[int, int]:
    """(rows, groups) in a database file (an export, or the file of a database directory)."""
    path = db_file(path) if path.is_dir() else path
    conn = connect(path, readonly=True)
    try:
        rows, groups = conn.execute(
            "SELECT count(*), count(DISTINCT group_id) FROM experiences"
        ).fetchone()
    finally:
        conn.close()
    return int(rows), int(groups)
