"""Snapshots of an :class:`ExperienceDB`: an atomic single-file export, and merging one in."""

from __future__ import annotations

import errno
import os
import sqlite3
import uuid
from pathlib import Path

from dgcmjax.experience.database.audit import checked_group
from dgcmjax.experience.database.errors import ExperienceDBError
from dgcmjax.experience.database.files import (
    connect,
    db_file,
    explain,
    file_meta,
    fsync_path,
    remove_files,
    row_columns,
    sqlite_errors,
)
from dgcmjax.experience.database.groups import by_group
from dgcmjax.experience.database.writes import Writes


class Snapshots(Writes):
    """:meth:`export` to a file and :meth:`import_file` from one (its groups go in as writes)."""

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
                groups = source.execute(
                    f"SELECT {row_columns(source)} FROM experiences ORDER BY id"
                )
                return sum(
                    self._import_group(conn, g, path)
                    for g in by_group(groups)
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
        """Validate and insert one group of the file ``path`` (``SELECT {row_columns}`` records)."""
        uid, created = records[0][3], records[0][9]
        try:
            rows = checked_group(records, self.crop_size, self.descriptor_dim, path)
        except ExperienceDBError as e:
            raise ExperienceDBError(
                f"cannot import {path}: {e}; nothing was imported. Remove the group from the "
                "database it was exported from (python -m dgcmjax.commands.experience_db remove "
                "DIR GROUP) and export it again"
            ) from e
        self._insert_group(conn, [(uid, created, e) for e in rows])
        return 1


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
