"""Reading rows, groups and totals out of an :class:`ExperienceDB`."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from dgcmjax.experience.database.connection import Connection
from dgcmjax.experience.database.files import OUTCOMES, outcome_column, row_columns
from dgcmjax.experience.database.groups import GroupInfo, groups_from
from dgcmjax.experience.database.rows import decode_row
from dgcmjax.experience.record import Experience

_SQL_CHUNK = 500  # ids per "IN (...)" query
_UNLABELLED = "(unlabelled)"


class Reads(Connection):
    """Rows by id, the groups without their arrays, and their totals."""

    def __len__(self) -> int:
        """Number of rows (groups x their duplicates)."""
        with self._read() as conn:
            return conn.execute("SELECT count(*) FROM experiences").fetchone()[0]

    def count(self, outcome: str) -> int:
        """Number of rows of this ``outcome`` (one of ``OUTCOMES``)."""
        if outcome not in OUTCOMES:
            raise ValueError(f"outcome must be one of {', '.join(OUTCOMES)}, got {outcome!r}")
        with self._read() as conn:
            query = f"SELECT count(*) FROM experiences WHERE {outcome_column(conn)} = ?"
            return conn.execute(query, (outcome,)).fetchone()[0]

    def get(self, row_id: int) -> Experience:
        """The row with this id (KeyError if there is none)."""
        return self.get_many([row_id])[0]

    def get_many(self, ids: Sequence[int] | np.ndarray) -> list[Experience]:
        """The rows with these ids, in the given order (KeyError naming missing ids)."""
        wanted = [int(i) for i in np.asarray(ids, dtype=np.int64).ravel()]
        unique = sorted(set(wanted))
        found: dict[int, tuple] = {}
        with self._read() as conn:
            columns = row_columns(conn)
            for start in range(0, len(unique), _SQL_CHUNK):
                chunk = unique[start : start + _SQL_CHUNK]
                marks = ",".join("?" * len(chunk))
                for record in conn.execute(
                    f"SELECT {columns} FROM experiences WHERE id IN ({marks})", chunk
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
                f"class_name, source, created, {outcome_column(conn)} FROM experiences ORDER BY id"
            ).fetchall()
        return groups_from(records)

    def summary(self, groups: list[GroupInfo] | None = None) -> dict[str, Any]:
        """Totals of ``groups`` (default: all): rows, groups, per class ``{"groups", "rows"}``,
        groups per source kind, groups per outcome.

        A source's kind is its text before the first ':' ("trial:17" counts as "trial");
        unlabelled groups count under "(unlabelled)".
        """
        groups = self.groups() if groups is None else groups
        classes: dict[str, dict[str, int]] = {}
        sources: dict[str, int] = {}
        outcomes = dict.fromkeys(OUTCOMES, 0)
        for g in groups:
            outcomes[g.outcome] = outcomes.get(g.outcome, 0) + 1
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
            "outcomes": outcomes,
        }
