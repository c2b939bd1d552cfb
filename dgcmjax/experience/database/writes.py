"""Adding and removing groups: the writes of an :class:`ExperienceDB`."""

from __future__ import annotations

import sqlite3
import time
import uuid
from collections.abc import Sequence

from dgcmjax.experience.database.connection import Connection
from dgcmjax.experience.database.errors import ExperienceDBError
from dgcmjax.experience.database.files import INSERT_ROW
from dgcmjax.experience.database.index import REMOVALS
from dgcmjax.experience.database.rows import EncodedRow, encode_group
from dgcmjax.experience.record import Experience


class Writes(Connection):
    """:meth:`add_group` and :meth:`remove_group`, each one transaction."""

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
                (REMOVALS,),
            )
        self._index = None
        return int(removed)
