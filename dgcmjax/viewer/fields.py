"""The checked fields of a grasps.json: each malformed one a :class:`ViewInputError` that names it."""

from __future__ import annotations

from typing import Any

import numpy as np


class ViewInputError(ValueError):
    """A grasps.json (or what it names) the view cannot show; the message says what to fix."""


#: The largest id an experience can have (SQLite's INTEGER PRIMARY KEY is a signed 64-bit int).
MAX_EXPERIENCE_ID = 2**63 - 1


def pose(value: Any, what: str) -> np.ndarray:
    """``value`` as a finite (4, 4) pose."""
    T = np.asarray(value, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise ViewInputError(f"{what} is not a finite 4x4 pose")
    return T


def number(value: Any, what: str, positive: bool = False) -> float:
    """``value`` as a finite float (a JSON number, not a boolean); > 0 with ``positive``."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ViewInputError(f"{what} must be a number, got {str(value)[:40]!r}")
    try:
        x = float(value)
    except OverflowError:
        x = float("inf")
    if not np.isfinite(x) or (positive and x <= 0):
        raise ViewInputError(f"{what} must be a finite number{' > 0' if positive else ''}, got {x}")
    return x


def points(value: Any, what: str) -> np.ndarray:
    """``value`` as (N, 3) finite camera-frame points (metres); N may be 0."""
    points = np.asarray(value, dtype=np.float64)
    if points.size and (points.ndim != 2 or points.shape[1] != 3):
        raise ViewInputError(f"{what} must be a list of [x, y, z] points, got shape {points.shape}")
    if not np.isfinite(points).all():
        raise ViewInputError(f"{what} holds NaN or infinite coordinates")
    return points.reshape(-1, 3)


def experience_id(value: Any, what: str) -> int:
    """``value`` as an experience id: an integer in 0..2**63 - 1 (a database row's id)."""
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= MAX_EXPERIENCE_ID:
        raise ViewInputError(
            f"{what} must be an experience id, an integer in 0..{MAX_EXPERIENCE_ID}, got "
            f"{str(value)[:40]!r}"
        )
    return value


def path_text(value: Any, what: str) -> str:
    """``value`` as a non-empty path string."""
    if not isinstance(value, str) or not value:
        raise ViewInputError(f"{what} must be a file path (a non-empty string), got {value!r}")
    return value
