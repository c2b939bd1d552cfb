"""A stored grasp (a group of rows): :class:`GroupInfo`, and records read back by group."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator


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
        outcome: "succeeded" (a grasp that held, or an annotation) or "failed".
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
    outcome: str = "succeeded"


def groups_from(records: list[tuple]) -> list[GroupInfo]:
    """GroupInfos from ``(group_id, group_size, group_uid, id, rotation_deg, width, object_id,
    class_name, source, created, outcome)`` records in id order."""
    rows: dict[int, list[tuple]] = {}
    for record in records:
        rows.setdefault(record[0], []).append(record)
    out = []
    for group, members in rows.items():
        _, size, uid, _, _, width, object_id, class_name, source, created, outcome = members[0]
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
                outcome=outcome,
            )
        )
    return out


def by_group(records: Iterator[tuple]) -> Iterator[list[tuple]]:
    """Consecutive ``SELECT {row_columns}`` records (in id order) bundled by group id."""
    current: list[tuple] = []
    for record in records:
        if current and record[1] != current[0][1]:
            yield current
            current = []
        current.append(record)
    if current:
        yield current
