"""The experience database directory, :class:`ExperienceDB`: making, opening and closing one."""

from __future__ import annotations

import os
import time
import uuid
from pathlib import Path

from dgcmjax.experience.database.audit import Audit
from dgcmjax.experience.database.errors import AlreadyExistsError, ExperienceDBError
from dgcmjax.experience.database.files import (
    DB_FILE,
    SCHEMA_VERSION,
    check_fingerprint,
    check_schema,
    connect,
    db_file,
    initialise,
    migrate,
    publish,
    read_meta,
    remove_files,
    sqlite_errors,
    writable,
)
from dgcmjax.experience.database.groups import GroupInfo
from dgcmjax.experience.database.index import Index
from dgcmjax.experience.database.reads import Reads
from dgcmjax.experience.database.snapshot import Snapshots

__all__ = ["ExperienceDB", "GroupInfo"]


class ExperienceDB(Snapshots, Reads, Index, Audit):
    """An experience database directory (see the package docstring); use as a context manager.

    Make one with :meth:`create`, open one with :meth:`open`. A connection belongs to the thread
    that opened it; open one per process (or thread) that reads or writes.

    Its methods come from one module each: writes (:class:`~.writes.Writes`), export and import
    (:class:`~.snapshot.Snapshots`), reads (:class:`~.reads.Reads`), k-NN
    (:class:`~.index.Index`) and :meth:`check` (:class:`~.audit.Audit`), all on the connection
    and transactions of :class:`~.connection.Connection`.
    """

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
                refuse). A writable file of an older schema is migrated on opening (schema 1,
                without outcomes: every row a success). A database this process cannot write (:func:`writable`: a read-only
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
            if int(meta["schema_version"]) < SCHEMA_VERSION and not readonly:
                migrate(conn, path)  # (read-only, a schema 1 file reads as all successes)
                meta = read_meta(conn, path)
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
