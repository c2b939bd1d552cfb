"""The open SQLite connection of an :class:`ExperienceDB`, and its read and write transactions."""

from __future__ import annotations

import contextlib
import sqlite3
from collections.abc import Iterator
from pathlib import Path

from dgcmjax.experience.database.errors import ExperienceDBError
from dgcmjax.experience.database.files import sqlite_errors
from dgcmjax.experience.knn import DescriptorIndex


class Connection:
    """What every part of :class:`ExperienceDB` shares: the connection, the file, its meta, the
    k-NN index's state, and the transactions."""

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
