"""The experience database's error, and the fixes its messages name."""

from __future__ import annotations

FIX_CORRUPT = (
    "restore it from an export (python -m dgcmjax.commands.experience_db import FILE DIR into a "
    "new directory) or build a new database"
)


def fix_rows(which: str = "those groups") -> str:
    """How to drop bad groups (``which``: "those groups", "group 7")."""
    return (
        f"remove {which} (python -m dgcmjax.commands.experience_db remove DIR GROUP, or "
        "ExperienceDB.remove_group)"
    )


class ExperienceDBError(Exception):
    """A database that cannot be used as asked; the message names the file and the fix."""


class AlreadyExistsError(ExperienceDBError):
    """:meth:`ExperienceDB.create` found a database in place (another writer made it first)."""
