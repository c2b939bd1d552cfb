"""Experience rows in and out of the database: every row validated against the Experience
contract (docs/design.md section 3) and encoded for the ``experiences`` columns, and decoded."""

from __future__ import annotations

import unicodedata
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from dgcmjax.experience.database.errors import FIX_CORRUPT, ExperienceDBError, fix_rows
from dgcmjax.experience.database.files import OUTCOMES
from dgcmjax.experience.database.npz import read_npz, write_npz
from dgcmjax.experience.record import Experience
from render.gripper import MAX_GRASP_WIDTH

_RIGID_TOL = 1e-4  # T_cam_grasp's rotation block: |R^T R - I| and |det R - 1| below this


class EncodedRow(NamedTuple):
    """A validated row, ready for the ``experiences`` columns."""

    rotation_deg: float
    width: float
    object_id: str | None
    class_name: str | None
    source: str
    descriptor: bytes
    arrays: bytes
    outcome: str


def _array_specs(crop_size: int, dim: int) -> dict[str, tuple[tuple[int, ...], type]]:
    """Shape and dtype of every required array of a row (the Experience contract)."""
    s = crop_size
    return {
        "descriptor": ((dim,), np.float32),
        "normals": ((s, s, 3), np.float32),
        "vdnoc": ((s, s, 3), np.float32),
        "mask": ((s, s), np.bool_),
        "depth_crop": ((s, s), np.float32),
        "roi": ((s, s), np.bool_),
        "K_crop": ((3, 3), np.float64),
        "vdnoc_center": ((3,), np.float64),
        "vdnoc_extent": ((3,), np.float64),
        "T_cam_grasp": ((4, 4), np.float64),
    }


def _checked_array(value: Any, name: str, shape: tuple[int, ...] | None, dtype: type) -> np.ndarray:
    """``value`` as an array of ``dtype``; ValueError unless of ``shape`` (None: any) and finite."""
    if value is None:
        raise ValueError(f"{name} is missing")
    a = np.asarray(value)
    if shape is not None and a.shape != shape:
        raise ValueError(f"{name} has shape {a.shape}, expected {shape}")
    if a.dtype.kind not in "biuf":
        raise ValueError(f"{name} has dtype {a.dtype}, expected numbers")
    a = a.astype(dtype, copy=False)
    if a.dtype.kind == "f" and not np.isfinite(a).all():
        raise ValueError(f"{name} has NaN or inf values")
    return a


def _check_label(name: str, value: str) -> None:
    """ValueError when a label holds control or format characters (newlines, terminal escapes)."""
    bad = [c for c in value if unicodedata.category(c) in ("Cc", "Cf", "Zl", "Zp")]
    if bad:
        raise ValueError(
            f"{name} {value!r} holds control characters {sorted(set(bad))!r}: labels are one "
            "line of printable text (no newlines, tabs or terminal escapes)"
        )


def _grasp_reach(width: float) -> float:
    """Metres: the farthest a point of a ROI can lie from its grasp's origin (the corner of the
    closing region, :class:`dgcmjax.experience.transfer.ClosingRegion`, of a grasp of ``width``),
    plus 1 mm for the rounding of stored float32 depths."""
    from dgcmjax.experience.transfer import REGION

    half_x = width / 2 + REGION.slack
    return float(np.sqrt(half_x**2 + REGION.half_depth**2 + max(REGION.reach, REGION.pad) ** 2))


def _check_roi(arrays: dict[str, np.ndarray], width: float) -> None:
    """ValueError unless the ROI can yield a grasp: not empty, on the object, with valid depth,
    and the grasp's origin within reach of it (a grasp 50 m away has none)."""
    from render.camera import pixel_rays

    roi, mask, depth = arrays["roi"], arrays["mask"], arrays["depth_crop"]
    if (roi & ~mask).any():
        raise ValueError(
            f"roi has {int((roi & ~mask).sum())} pixels off the mask (roi must lie on it)"
        )
    # Empty only: a few pixels (fewer than transfer.MIN_ROI_POINTS) cannot transfer either, but
    # the robot's prior experience stores such annotations; `remember` refuses them itself.
    if not roi.any():
        raise ValueError(
            "roi is empty: no object surface lies between the fingers of this grasp (is "
            "T_cam_grasp in this view's camera frame, in metres?)"
        )
    if not (depth[mask] > 0).all():
        raise ValueError("depth_crop must be positive (metres) on every mask pixel")
    S = mask.shape[0]
    points = pixel_rays(arrays["K_crop"], S, S)[roi] * depth[roi][:, None].astype(np.float64)
    gap = float(np.linalg.norm(points - arrays["T_cam_grasp"][:3, 3], axis=1).min())
    reach = _grasp_reach(width) + 1e-3
    if gap > reach:
        raise ValueError(
            f"T_cam_grasp lies {gap:.3g} m from the nearest roi point, but a grasp's roi lies "
            f"within {reach:.3g} m of it: the grasp is not on this view's object (give it in "
            "this view's camera frame, in metres)"
        )


def _check_rigid(T: np.ndarray) -> None:
    """ValueError unless the (4, 4) ``T`` is a rotation and translation (bottom row 0 0 0 1)."""
    R = T[:3, :3]
    ok = np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]) and np.allclose(
        R.T @ R, np.eye(3), atol=_RIGID_TOL
    )
    if not ok or abs(np.linalg.det(R) - 1.0) > _RIGID_TOL:
        raise ValueError("T_cam_grasp is not a rigid transform (rotation block and [0, 0, 0, 1])")


def _checked_optional(row: Experience, dim: int, first: bool) -> dict[str, np.ndarray]:
    """The row's optional arrays (code, skips_<i>, full image) that are present, checked."""
    out: dict[str, np.ndarray] = {}
    if row.code is not None:
        out["code"] = _checked_array(row.code, "code", (dim,), np.float32)
    if row.skips is not None:
        if row.code is None:
            raise ValueError("skips are given but code is None (skips belong to a code)")
        for i, skip in enumerate(row.skips):
            out[f"skips_{i}"] = _checked_array(skip, f"skips[{i}]", None, np.float32)
            if out[f"skips_{i}"].ndim != 3:
                raise ValueError(f"skips[{i}] has shape {np.shape(skip)}, expected (h, w, C)")
    image = (row.depth, row.image_mask, row.K)
    if all(v is None for v in image):
        return out
    if not first:
        raise ValueError("depth/image_mask/K belong on the group's first row only (None here)")
    out["depth"] = _checked_array(row.depth, "depth", None, np.float32)
    if out["depth"].ndim != 2:
        raise ValueError(f"depth has shape {out['depth'].shape}, expected (H, W)")
    out["image_mask"] = _checked_array(row.image_mask, "image_mask", out["depth"].shape, np.bool_)
    out["K"] = _checked_array(row.K, "K", (3, 3), np.float64)
    return out


def _checked_scalars(row: Experience, first: Experience) -> tuple[float, float]:
    """(rotation_deg, width) of the row; ValueError unless finite and labelled like ``first``."""
    rotation, width = float(row.rotation_deg), float(row.width)
    if not np.isfinite(rotation):
        raise ValueError(f"rotation_deg must be finite, got {row.rotation_deg}")
    if not (np.isfinite(width) and 0.0 < width <= MAX_GRASP_WIDTH):
        raise ValueError(
            f"width must be the grasp's opening in metres, 0 < width <= {MAX_GRASP_WIDTH} (the "
            f"hand's widest, render.gripper.MAX_GRASP_WIDTH), got {row.width}"
        )
    if not (isinstance(row.source, str) and row.source):
        raise ValueError(f"source must be a non-empty string, got {row.source!r}")
    for name in ("object_id", "class_name", "source"):
        value = getattr(row, name)
        if value is not None and not isinstance(value, str):
            raise ValueError(f"{name} must be a string or None, got {type(value).__name__}")
        if value is not None:
            _check_label(name, value)
        if value != getattr(first, name):
            raise ValueError(f"{name} {value!r} differs from the first row's (one grasp)")
    if row.outcome not in OUTCOMES:
        raise ValueError(f"outcome must be one of {', '.join(OUTCOMES)}, got {row.outcome!r}")
    if row.outcome != first.outcome:
        raise ValueError(f"outcome {row.outcome!r} differs from the first row's (one grasp)")
    return rotation, width


def _encode_arrays(arrays: dict[str, np.ndarray], n_skips: int) -> bytes:
    """One npz blob of the arrays (descriptor excluded) and the skip count (-1: skips None)."""
    return write_npz({"skips_count": np.int64(n_skips), **arrays})


def _encode_row(
    row: Experience, first: Experience, index: int, crop_size: int, dim: int
) -> EncodedRow:
    """Validate row ``index`` of a group whose first row is ``first`` and encode it."""
    if not isinstance(row, Experience):
        raise ValueError(f"expected an Experience, got {type(row).__name__}")
    if index == 0 and row.rotation_deg != 0:
        raise ValueError(
            f"the first row is the view as seen: rotation_deg 0, got {row.rotation_deg}"
        )
    arrays = {
        name: _checked_array(getattr(row, name), name, shape, dtype)
        for name, (shape, dtype) in _array_specs(crop_size, dim).items()
    }
    _check_rigid(arrays["T_cam_grasp"])
    rotation, width = _checked_scalars(row, first)
    _check_roi(arrays, width)
    arrays.update(_checked_optional(row, dim, first=index == 0))
    descriptor = arrays.pop("descriptor").astype("<f4").tobytes()
    n_skips = -1 if row.skips is None else len(row.skips)
    return EncodedRow(
        rotation,
        width,
        row.object_id,
        row.class_name,
        row.source,
        descriptor,
        _encode_arrays(arrays, n_skips),
        row.outcome,
    )


def encode_group(
    rows: Sequence[Experience], crop_size: int, dim: int, outcome: str = "nothing was stored"
) -> list[EncodedRow]:
    """Validate and encode a group; ExperienceDBError naming the row and field otherwise (its
    message ends with ``outcome``). The one validation of add, import and check."""
    if len(rows) == 0:
        raise ExperienceDBError("a group needs at least one row (the view as seen)")
    encoded = []
    for i, row in enumerate(rows):
        try:
            encoded.append(_encode_row(row, rows[0], i, crop_size, dim))
        except (ValueError, TypeError) as e:
            raise ExperienceDBError(
                f"row {i} of the group: {e} (this database: crop_size {crop_size}, "
                f"descriptor_dim {dim}); {outcome}"
            ) from e
    return encoded


def validate_group(rows: Sequence[Experience], crop_size: int, descriptor_dim: int) -> None:
    """ExperienceDBError unless :meth:`ExperienceDB.add_group` would store ``rows`` in a
    database of this crop size S and descriptor size D (the very checks it runs; to refuse bad
    input before anything is created)."""
    encode_group(rows, crop_size, descriptor_dim)


# --------------------------------------------------------------------------- decoding


def decode_row(record: tuple, dim: int, path: Path) -> Experience:
    """An Experience from one ``SELECT {row_columns}`` record of ``path`` (id and group set)."""
    row_id, group, _, _, rotation, width, object_id, class_name, source, _, desc, blob = record[:12]
    fix = f"{fix_rows(f'group {group}')}, or {FIX_CORRUPT}"
    if not isinstance(desc, bytes) or len(desc) != 4 * dim:
        size = len(desc) if isinstance(desc, bytes) else type(desc).__name__
        raise ExperienceDBError(
            f"row {row_id} (group {group}) of {path} has a descriptor of {size} bytes, expected "
            f"{4 * dim} (descriptor_dim {dim} float32): {fix}"
        )
    try:
        arrays = read_npz(blob)
        n_skips = int(arrays.pop("skips_count"))
        skips = None if n_skips < 0 else tuple(arrays.pop(f"skips_{i}") for i in range(n_skips))
        return Experience(
            descriptor=np.frombuffer(desc, dtype="<f4").astype(np.float32),
            **arrays,
            width=float(width),
            rotation_deg=float(rotation),
            skips=skips,
            object_id=object_id,
            class_name=class_name,
            source=source,
            outcome=record[12],
            group=int(group),
            id=int(row_id),
        )
    except (ValueError, KeyError, TypeError) as e:
        message = f"row {row_id} (group {group}) of {path} cannot be decoded ({e}): {fix}"
        raise ExperienceDBError(message) from e
