"""Validating what an :class:`ExperienceDB` holds: :meth:`~ExperienceDB.check`."""

from __future__ import annotations

from pathlib import Path

from dgcmjax.experience.database.connection import Connection
from dgcmjax.experience.database.errors import FIX_CORRUPT, ExperienceDBError, fix_rows
from dgcmjax.experience.database.files import row_columns
from dgcmjax.experience.database.groups import by_group
from dgcmjax.experience.database.rows import EncodedRow, decode_row, encode_group


class Audit(Connection):
    """:meth:`check`: the file's integrity, whole groups, every row valid."""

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
            records = conn.execute(f"SELECT {row_columns(conn)} FROM experiences ORDER BY id")
            for group in by_group(records):
                try:
                    checked_group(group, self.crop_size, self.descriptor_dim, self.path)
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


def checked_group(records: list[tuple], crop_size: int, dim: int, path: Path) -> list[EncodedRow]:
    """A stored group (``SELECT {row_columns}`` records of ``path``) decoded and validated as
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
