"""The descriptors of an :class:`ExperienceDB` and its exact k-NN, kept in memory between calls.

Retrieval for transfer (:meth:`Index.knn`) sees the rows that succeeded only: a failed attempt
(outcome "failed") is never a grasp to carry over; :meth:`Index.knn_failures` searches those.
"""

from __future__ import annotations

import numpy as np

from dgcmjax.experience.database.connection import Connection
from dgcmjax.experience.database.errors import FIX_CORRUPT, ExperienceDBError, fix_rows
from dgcmjax.experience.database.files import outcome_column
from dgcmjax.experience.knn import DescriptorIndex

REMOVALS = "removed_groups"  # meta key: how many groups were ever removed (index reloads)


class Index(Connection):
    """:meth:`knn` on an in-memory index that loads only the rows committed since its last call."""

    def descriptors(self, outcome: str = "succeeded") -> tuple[np.ndarray, np.ndarray]:
        """(ids (N,) int64 ascending, descriptors (N, D) float32) of the rows of ``outcome``."""
        return self._descriptors_after(0, outcome)

    def _descriptors_after(
        self, last_id: int, outcome: str = "succeeded"
    ) -> tuple[np.ndarray, np.ndarray]:
        with self._read() as conn:
            records = conn.execute(
                "SELECT id, descriptor FROM experiences "
                f"WHERE id > ? AND {outcome_column(conn)} = ? ORDER BY id",
                (last_id, outcome),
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
        """Exact k nearest successful rows by Euclidean descriptor distance (see
        DescriptorIndex.search); failed rows are never returned (:meth:`knn_failures`).

        Args:
            query: (D,) or (Q, D) descriptors.
            k: neighbours per query, clipped to the number of rows.

        Returns:
            ids (Q, k) int64 and distances (Q, k) float32, nearest first. Rows committed by any
            process up to this call are included.
        """
        return self._refreshed_index().search(query, k)

    def knn_failures(self, query: np.ndarray, k: int = 10) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`knn` over the failed rows only (read afresh each call: failures are few);
        (Q, 0) arrays when there are none."""
        ids, matrix = self._descriptors_after(0, "failed")
        return DescriptorIndex(matrix, ids, copy=False).search(query, k)

    def _refreshed_index(self) -> DescriptorIndex:
        """The in-memory index, loading only the rows added since the last call (all of them
        again after a removal by any process)."""
        with self._read() as conn:
            top = conn.execute("SELECT coalesce(max(id), 0) FROM experiences").fetchone()[0]
            removals = conn.execute(
                "SELECT coalesce(max(CAST(value AS INTEGER)), 0) FROM meta WHERE key = ?",
                (REMOVALS,),
            ).fetchone()[0]
        if removals != self._indexed_removals:
            self._index, self._indexed_to, self._indexed_removals = None, 0, removals
        if self._index is None or top > self._indexed_to:
            ids, matrix = self._descriptors_after(self._indexed_to)
            if self._index is None:
                self._index = DescriptorIndex(matrix, ids, copy=False)
            else:
                self._index.append(matrix, ids)
            # past the failed rows too (never indexed), and what was loaded (committed since)
            self._indexed_to = max(top, int(ids[-1]) if len(ids) else 0)
        return self._index
