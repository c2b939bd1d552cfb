"""A dataset directory: manifest, stored canonical objects, atomic file writes.

```
DIR/manifest.json         config, seed, versions, intrinsics, objects, sample and shard counts
DIR/objects/<id>.ply      canonical mesh of every object (metres, canonical frame)
DIR/objects/<id>.npz      the same mesh plus surface points/normals and grasp annotations
DIR/shards/NNNNN.zip      samples (render.shards)
```

Everything in the directory is a pure function of the config; two machines writing the same
dataset write identical manifests and object files. Both are published once (render.tempfiles):
whichever task gets there first creates the file whole, and the others leave it as it is.
"""

from __future__ import annotations

import errno
import json
import math
import platform
import re
from collections.abc import Sequence
from functools import cache
from importlib import metadata
from pathlib import Path

import ml_collections
import numpy as np
import trimesh

from configs.loader import config_to_json
from render.objects import GraspAnnotation, ObjectModel
from render.objects.model import SYMMETRIES
from render.shards import FORMAT, npz_bytes
from render.tempfiles import TEMP_MARK, publish_once

MANIFEST = "manifest.json"


class DatasetError(RuntimeError):
    """A dataset directory that cannot be used as asked; the message says why and what to do."""


class DatasetWriteError(DatasetError):
    """Writing into a dataset directory failed (a full disk, a read-only directory, ...)."""


def write_error(err: OSError, root: Path) -> DatasetWriteError:
    """A one-line :class:`DatasetWriteError` for an ``OSError`` met while writing ``root``."""
    where = str(err.filename or root)
    if TEMP_MARK in Path(where).name:  # name the file being written, not its temporary
        where = str(Path(where).with_name(Path(where).name.rpartition(TEMP_MARK)[0]))
    reason = err.strerror or str(err)
    if err.errno in (errno.ENOSPC, errno.EDQUOT):
        hint = (
            "free space there (or give another --out) and rerun the same command: complete "
            "shards are kept, no temporary file is left"
        )
    elif err.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
        hint = "the dataset directory is not writable: give a writable --out"
    else:
        hint = "fix the cause and rerun the same command: complete shards are kept"
    return DatasetWriteError(f"cannot write {where}: {reason}; {hint}")


def software_versions() -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in ("dgcmjax", "numpy", "scipy", "mujoco", "trimesh", "manifold3d"):
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "absent"
    return versions


#: The keys of a manifest's object entry (:func:`object_entry`).
OBJECT_ENTRY_FIELDS = (
    "object_id", "class_name", "symmetry", "source", "params", "mesh", "arrays",
    "num_surface_points", "extents_m",
)  # fmt: skip
#: Manifest fields :func:`build_manifest` copies out of the config, and the config field each is.
DERIVED_FROM_CONFIG = {
    "intrinsics": "camera",
    "seed": "seed",
    "crop_size": "crop_size",
    "depth_resolution_m": "depth_resolution_m",
}


def object_entry(obj: ObjectModel) -> dict:
    return {
        "object_id": obj.object_id,
        "class_name": obj.class_name,
        "symmetry": obj.symmetry,
        "source": obj.source,
        "params": obj.params,
        "mesh": f"objects/{obj.object_id}.ply",
        "arrays": f"objects/{obj.object_id}.npz",
        "num_surface_points": len(obj.surface_points),
        "extents_m": [float(x) for x in obj.mesh.extents],
    }


def build_manifest(
    config: ml_collections.ConfigDict,
    objects: Sequence[ObjectModel],
    num_samples: int,
    num_shards: int,
) -> dict:
    return {
        "format": FORMAT,
        "config": json.loads(config_to_json(config)),
        "seed": int(config.seed),
        "versions": software_versions(),
        "intrinsics": dict(config.camera),
        "crop_size": int(config.crop_size),
        "depth_resolution_m": float(config.depth_resolution_m),
        "num_samples": int(num_samples),
        "num_shards": int(num_shards),
        "samples_per_shard": -(-num_samples // num_shards),
        "objects": [object_entry(o) for o in objects],
    }


def check_compatible(existing: dict, manifest: dict, root: Path) -> None:
    """Refuse to add shards to a directory made from another config (or shard split)."""
    keys = ("config", "num_shards", "format")
    diff = [k for k in keys if existing.get(k) != manifest.get(k)]
    if not diff:
        return
    fields = []
    if "config" in diff:
        old, new = existing.get("config", {}), manifest["config"]
        fields = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
    raise DatasetError(
        f"{root} already holds a dataset made with a different "
        f"{', '.join(diff)}{f' (fields: {fields})' if fields else ''}; use another --out "
        "directory, or delete this one to regenerate it"
    )


def manifest_bytes(manifest: dict) -> bytes:
    return json.dumps(manifest, indent=1, sort_keys=True).encode()


def write_manifest(root: Path, manifest: dict) -> bool:
    """Publish ``manifest.json`` unless it exists; True when this call created it."""
    return publish_once(Path(root) / MANIFEST, manifest_bytes(manifest))


def read_manifest(root: Path) -> dict:
    """The validated manifest of a dataset directory (:func:`validate_manifest`)."""
    path = Path(root) / MANIFEST
    if not path.is_file():
        raise DatasetError(
            f"{root} is not a dataset directory ({MANIFEST} is missing): generate one with "
            "`python -m render.generate --config configs/data/smoke.py --out DIR`"
        )
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise DatasetError(f"{path} is corrupt ({err}): regenerate the dataset") from err
    validate_manifest(manifest, path)
    return manifest


def _int(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def validate_manifest(manifest: object, path: Path) -> None:
    """Refuse a manifest that render.generate could not have written (hand-edited, foreign).

    Checks types, counts (samples = objects x poses x scales; every shard non-empty), the
    intrinsics and every object entry, that no field is unknown, and that what generation copies
    out of the config (:data:`DERIVED_FROM_CONFIG`: intrinsics, seed, crop size, depth
    resolution) equals the config's own.

    Raises:
        DatasetError: naming the file and the field.
    """

    def need(ok: bool, field: str, what: str, value: object = None) -> None:
        if not ok:
            shown = repr(value)
            shown = shown if len(shown) <= 60 else shown[:57] + "..."
            raise DatasetError(
                f"{path}: field {field!r} {what}, got {shown}; this is not a manifest that "
                "render.generate wrote: restore it, or regenerate the dataset"
            )

    need(
        isinstance(manifest, dict), "<top level>", "must be a JSON object", type(manifest).__name__
    )
    m: dict = manifest  # type: ignore[assignment]
    required = (
        "format", "config", "seed", "versions", "intrinsics", "crop_size",
        "depth_resolution_m", "num_samples", "num_shards", "samples_per_shard", "objects",
    )  # fmt: skip
    for key in required:
        need(key in m, key, "is missing", None)
    unknown = sorted(set(m) - set(required))
    if unknown:
        need(False, unknown[0], "is not a manifest field", m[unknown[0]])
    need(m["format"] == FORMAT and _int(m["format"]), "format", f"must be {FORMAT}", m["format"])
    need(isinstance(m["config"], dict), "config", "must be an object", m["config"])
    need(_int(m["seed"]), "seed", "must be an integer", m["seed"])
    need(isinstance(m["versions"], dict), "versions", "must be an object", m["versions"])
    intr = m["intrinsics"]
    need(isinstance(intr, dict), "intrinsics", "must be an object", intr)
    for key in ("fx", "fy", "cx", "cy"):
        value = intr.get(key)
        ok = _number(value) and (value > 0 or key in ("cx", "cy"))
        need(ok, f"intrinsics.{key}", "must be a finite number (> 0 for fx, fy)", value)
    for key in ("width", "height"):
        value = intr.get(key)
        need(_int(value) and value >= 1, f"intrinsics.{key}", "must be an integer >= 1", value)
    need(
        _int(m["crop_size"]) and m["crop_size"] >= 1,
        "crop_size",
        "must be an integer >= 1",
        m["crop_size"],
    )
    resolution = m["depth_resolution_m"]
    need(
        _number(resolution) and resolution > 0,
        "depth_resolution_m",
        "must be a number > 0",
        resolution,
    )
    objects = m["objects"]
    need(
        isinstance(objects, list) and len(objects) >= 1,
        "objects",
        "must be a non-empty list",
        objects,
    )
    seen: set[str] = set()
    for i, entry in enumerate(objects):
        name = f"objects[{i}]"
        need(isinstance(entry, dict), name, "must be an object", entry)
        unknown = sorted(set(entry) - set(OBJECT_ENTRY_FIELDS))
        if unknown:
            need(False, f"{name}.{unknown[0]}", "is not an object field", entry[unknown[0]])
        oid = entry.get("object_id")
        ok = isinstance(oid, str) and re.fullmatch(r"[A-Za-z0-9._-]+", oid) is not None
        need(ok and oid not in seen, f"{name}.object_id", "must be a unique file-safe name", oid)
        seen.add(oid)
        for key in ("class_name", "source"):
            value = entry.get(key)
            need(
                isinstance(value, str) and value != "",
                f"{name}.{key}",
                "must be a non-empty string",
                value,
            )
        need(
            entry.get("symmetry") in SYMMETRIES,
            f"{name}.symmetry",
            f"must be one of {SYMMETRIES}",
            entry.get("symmetry"),
        )
        need(
            isinstance(entry.get("params"), dict),
            f"{name}.params",
            "must be an object",
            entry.get("params"),
        )
        for key, suffix in (("mesh", "ply"), ("arrays", "npz")):
            want = f"objects/{oid}.{suffix}"
            need(entry.get(key) == want, f"{name}.{key}", f"must be {want!r}", entry.get(key))
        points = entry.get("num_surface_points")
        need(
            _int(points) and points >= 1,
            f"{name}.num_surface_points",
            "must be an integer >= 1",
            points,
        )
        extents = entry.get("extents_m")
        ok = (
            isinstance(extents, list)
            and len(extents) == 3
            and all(_number(x) and x > 0 for x in extents)
        )
        need(ok, f"{name}.extents_m", "must be three lengths > 0 (metres)", extents)
    config = m["config"]
    for key in ("poses_per_object", "scales_per_pose"):
        value = config.get(key)
        need(_int(value) and value >= 1, f"config.{key}", "must be an integer >= 1", value)
    # What build_manifest copies out of the config must still be the config's own.
    for key, config_key in DERIVED_FROM_CONFIG.items():
        need(
            m[key] == config.get(config_key),
            key,
            f"must equal config.{config_key} ({config.get(config_key)!r}): the manifest "
            "disagrees with its own config",
            m[key],
        )
    total, shards, per = m["num_samples"], m["num_shards"], m["samples_per_shard"]
    expected = len(objects) * config["poses_per_object"] * config["scales_per_pose"]
    need(
        _int(total) and total == expected,
        "num_samples",
        f"must be objects x poses x scales = {len(objects)} x {config['poses_per_object']} x "
        f"{config['scales_per_pose']} = {expected}",
        total,
    )
    need(
        _int(shards) and 1 <= shards <= total, "num_shards", f"must be an integer 1-{total}", shards
    )
    need(
        _int(per) and per == -(-total // shards),
        "samples_per_shard",
        f"must be ceil(num_samples / num_shards) = {-(-total // shards)}",
        per,
    )
    need(
        -(-total // per) == shards,
        "num_shards",
        f"leaves empty shards with {per} samples each",
        shards,
    )


# -- objects -----------------------------------------------------------------------------------
def object_arrays_path(root: Path, object_id: str) -> Path:
    return Path(root) / "objects" / f"{object_id}.npz"


def save_object(root: Path, obj: ObjectModel, key: str = "") -> bool:
    """Publish the object's PLY (for people and other tools) and NPZ (for fast reloading).

    Each file is created once (a file already there is kept: it holds the same object when its
    key matches, see :func:`stored_object_key`); the NPZ comes last, so an NPZ that exists
    means both are complete. The NPZ also holds the manifest entry (``entry``, JSON) and ``key``
    (what the object is a pure function of, render.objects.spec.plan_objects). Returns
    whether this call created the NPZ.
    """
    root = Path(root)
    ply = trimesh.exchange.ply.export_ply(obj.mesh, encoding="binary")
    publish_once(root / "objects" / f"{obj.object_id}.ply", ply)
    arrays = {
        "vertices": np.asarray(obj.mesh.vertices, dtype=np.float64),
        "faces": np.asarray(obj.mesh.faces, dtype=np.int64),
        "surface_points": obj.surface_points,
        "surface_normals": obj.surface_normals,
        "grasp_poses": np.array([g.T_obj_grasp for g in obj.grasps]).reshape(-1, 4, 4),
        "grasp_widths": np.array([g.width for g in obj.grasps], dtype=np.float64),
        "grasp_kinds": np.array([g.kind for g in obj.grasps], dtype=str),
        "entry": np.array(json.dumps(object_entry(obj), sort_keys=True)),
        "key": np.array(key),
    }
    return publish_once(object_arrays_path(root, obj.object_id), npz_bytes(arrays))


def _read_arrays(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, KeyError) as err:
        raise DatasetError(
            f"object file {path} is missing or corrupt ({err}): delete it and rerun the same "
            "`python -m render.generate ...` command (objects are rewritten by render.generate)"
        ) from err


def stored_object_key(root: Path, object_id: str) -> str | None:
    """The key stored with object ``object_id`` in ``root``; None when absent or keyless."""
    path = object_arrays_path(root, object_id)
    if not path.is_file():
        return None
    arrays = _read_arrays(path)
    return str(arrays["key"]) if "key" in arrays else None


def load_object(root: Path, entry: dict | None = None, object_id: str | None = None) -> ObjectModel:
    """The stored :class:`ObjectModel` of a manifest entry (or, with ``object_id``, of the
    entry stored in the object's own NPZ)."""
    path = (
        Path(root) / entry["arrays"] if entry is not None else object_arrays_path(root, object_id)
    )
    arrays = _read_arrays(path)
    if entry is None:
        if "entry" not in arrays:
            raise DatasetError(f"object file {path} holds no manifest entry: delete it and rerun")
        entry = json.loads(str(arrays["entry"]))
    mesh = trimesh.Trimesh(arrays["vertices"], arrays["faces"], process=False)
    grasps = tuple(
        GraspAnnotation(T, float(w), str(k))
        for T, w, k in zip(
            arrays["grasp_poses"], arrays["grasp_widths"], arrays["grasp_kinds"], strict=True
        )
    )
    return ObjectModel(
        object_id=entry["object_id"],
        class_name=entry["class_name"],
        mesh=mesh,
        symmetry=entry["symmetry"],
        grasps=grasps,
        surface_points=arrays["surface_points"],
        surface_normals=arrays["surface_normals"],
        source=entry["source"],
        params=entry["params"],
    )


class StoredObjects(Sequence[ObjectModel]):
    """The objects of a dataset directory, each loaded on first access (a worker needs few)."""

    def __init__(self, root: Path, entries: Sequence[dict]) -> None:
        self.root = Path(root)
        self.entries = list(entries)
        self._load = cache(lambda k: load_object(self.root, self.entries[k]))

    def __len__(self) -> int:
        return len(self.entries)

    def __getitem__(self, k):  # type: ignore[override]
        if isinstance(k, slice):
            return [self[i] for i in range(len(self))[k]]
        if not 0 <= int(k) < len(self):
            raise IndexError(f"object index {k} out of range for {len(self)} objects")
        return self._load(int(k))
