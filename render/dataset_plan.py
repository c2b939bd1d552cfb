"""What a dataset call will make, decided before anything is written: the config and shard
checks, the plan (objects, manifest, shards asked for), and publishing it (objects and manifest
written atomically; render.manifest)."""

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import ml_collections
import numpy as np
from tqdm import tqdm

from configs.loader import ConfigError, config_to_json
from render.manifest import (
    MANIFEST,
    DatasetError,
    build_manifest,
    check_compatible,
    load_object,
    object_arrays_path,
    read_manifest,
    save_object,
    stored_object_key,
    write_manifest,
)
from render.objects import ObjectModel
from render.objects.similarity import check_distinct_shapes
from render.objects.spec import plan_objects
from render.synth import num_samples
from render.tempfiles import remove_leftovers
from render.ziparchive import MAX_MEMBERS


def shard_range(k: int, total: int, num_shards: int) -> range:
    per = -(-total // num_shards)
    return range(k * per, min((k + 1) * per, total))


def default_num_shards(config: ml_collections.ConfigDict, total: int) -> int:
    return max(1, -(-total // config.samples_per_shard))


def is_int(value: object) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool)


def _is_number(value: object) -> bool:
    return isinstance(value, int | float | np.number) and not isinstance(value, bool)


def check_config(config: ml_collections.ConfigDict) -> None:
    """Refuse a data config whose counts or ranges cannot make a dataset.

    Raises:
        ConfigError: naming the field, the value and what it must be.
    """

    def need(ok: bool, field: str, what: str) -> None:
        if not ok:
            value = config[field] if "." not in field else config.camera[field.split(".")[1]]
            raise ConfigError(f"--config.{field}={value!r}: {what}")

    def positive_int(field: str) -> None:
        need(is_int(config[field]) and config[field] >= 1, field, "must be an integer >= 1")

    def positive(field: str) -> None:
        value = config[field]
        need(_is_number(value) and np.isfinite(value) and value > 0, field, "must be a number > 0")

    def interval(field: str, low: float, high: float) -> None:
        value = config[field]
        ok = (
            isinstance(value, tuple | list)
            and len(value) == 2
            and all(_is_number(v) and np.isfinite(v) for v in value)
            and low <= value[0] <= value[1] <= high
        )
        need(ok, field, f"must be a pair (lo, hi) with {low} <= lo <= hi <= {high}")

    need(is_int(config.seed) and config.seed >= 0, "seed", "must be an integer >= 0")
    need(isinstance(config.objects, str), "objects", "must be a comma-separated string")
    for field in ("instances_per_class", "poses_per_object", "scales_per_pose"):
        positive_int(field)
    positive_int("samples_per_shard")
    need(
        config.samples_per_shard <= MAX_MEMBERS - 2,
        "samples_per_shard",
        f"must be at most {MAX_MEMBERS - 2:,} (a shard is one ZIP archive of its samples and "
        f"2 more members, {MAX_MEMBERS:,} at most)",
    )
    interval("scale_range", 1e-3, 1e3)
    interval("distance_m", 1e-2, 1e3)
    interval("view_angles_deg", -180.0, 180.0)
    margin = config.image_margin
    need(_is_number(margin) and 0 <= margin < 0.5, "image_margin", "must be in [0, 0.5)")
    for key in ("fx", "fy", "cx", "cy"):
        value = config.camera[key]
        ok = _is_number(value) and np.isfinite(value) and (value > 0 or key in ("cx", "cy"))
        need(ok, f"camera.{key}", "must be a finite number (> 0 for fx, fy)")
    for key in ("width", "height"):
        value = config.camera[key]
        need(is_int(value) and value >= 1, f"camera.{key}", "must be an integer >= 1 (pixels)")
    need(
        is_int(config.crop_size) and 8 <= config.crop_size <= 4096,
        "crop_size",
        "must be an integer 8-4096 (pixels)",
    )
    for field in ("crop_extent_m", "point_spacing_m", "depth_resolution_m"):
        positive(field)
    tolerance = config.visibility_tolerance_m
    need(_is_number(tolerance) and tolerance >= 0, "visibility_tolerance_m", "must be >= 0")
    deepest = (config.distance_m[1] + 1.0) / config.depth_resolution_m
    need(
        deepest < 65535,
        "depth_resolution_m",
        f"stores depth as uint16 multiples: {config.distance_m[1] + 1.0:g} m (the farthest "
        f"distance plus 1 m) would need {deepest:.0f} > 65535; use a coarser resolution",
    )
    level = config.compress_level
    need(is_int(level) and 0 <= level <= 9, "compress_level", "must be an integer 0-9")


def check_num_shards(num_shards: object, total: int, samples_per_shard: int) -> int:
    """A shard count that gives every shard at least one of the ``total`` samples.

    Raises:
        ConfigError: naming the count and a valid one.
    """
    if num_shards is None:
        return max(1, -(-total // samples_per_shard))
    if not is_int(num_shards) or num_shards < 1:
        raise ConfigError(f"--num-shards {num_shards}: must be an integer >= 1")
    num_shards = int(num_shards)
    per = -(-total // num_shards)
    used = -(-total // per)
    if used != num_shards:
        raise ConfigError(
            f"--num-shards {num_shards}: {total} samples in shards of {per} fill only {used} "
            f"shards, so {num_shards - used} would be empty; use --num-shards {used} or fewer"
        )
    return num_shards


def parse_shard_indices(text: str | None, num_shards: int) -> list[int]:
    """``None`` -> all; else comma-separated indices and ranges ``a-b`` (inclusive).

    Raises:
        ConfigError: a malformed item, a reversed range or an index out of range.
    """
    if text is None:
        return list(range(num_shards))
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        lo, dash, hi = part.partition("-")
        if not lo.strip().isdigit() or (dash and not hi.strip().isdigit()):
            raise ConfigError(
                f"--shard-index {text!r}: {part!r} is not K or A-B; use K, K1,K2 or A-B with "
                f"shard numbers 0-{num_shards - 1}"
            )
        first, last = int(lo), int(hi if dash else lo)
        if last < first:
            raise ConfigError(
                f"--shard-index {text!r}: the range {part} is reversed; write {last}-{first}"
            )
        out.extend(range(first, last + 1))
    if not out:
        raise ConfigError(f"--shard-index {text!r} names no shard; use K, K1,K2 or A-B")
    bad = [k for k in out if not 0 <= k < num_shards]
    if bad:
        raise ConfigError(
            f"--shard-index {bad[0]} is out of range: the dataset has {num_shards} shards "
            f"(0-{num_shards - 1})"
        )
    return sorted(set(out))


@dataclass
class DatasetPlan:
    """What a call will make, decided before anything is written."""

    manifest: dict
    objects: list[ObjectModel]
    keys: list[str]  # per object: what it is a pure function of (render.objects.spec)
    existing: bool  # the directory already holds this dataset's manifest
    shards: list[int]  # the shards asked for (made unless complete)


def plan_dataset(
    config: ml_collections.ConfigDict,
    out: Path,
    num_shards: int | None = None,
    show_progress: bool = True,
    prebuilt_objects: Sequence[ObjectModel] | None = None,
    shard_indices: str | None = None,
) -> DatasetPlan:
    """The dataset's objects and manifest, reusing what ``out`` holds; writes nothing.

    Objects already stored in ``out`` under the same key are loaded, not rebuilt; the others
    are built in memory (a mesh that fails leaves the directory untouched). A directory made
    from another config (or shard count) is refused with a :class:`DatasetError`.
    """
    check_config(config)
    existing = read_manifest(out) if (out / MANIFEST).is_file() else None
    if existing is not None:
        if num_shards is None:
            num_shards = existing.get("num_shards")
        # Refuse another config before building anything.
        check_compatible(existing, {**existing, "config": json.loads(config_to_json(config))}, out)
    plans = plan_objects(
        config.objects, config.instances_per_class, config.seed, config.point_spacing_m
    )
    total = num_samples(config, len(plans))
    num_shards = check_num_shards(num_shards, total, config.samples_per_shard)
    requested = parse_shard_indices(shard_indices, num_shards)
    entries = {e.get("object_id"): e for e in (existing or {}).get("objects", [])}
    objects: list[ObjectModel | None] = [None] * len(plans)
    if prebuilt_objects is not None:
        objects = list(prebuilt_objects)
    else:
        for i, plan in enumerate(plans):
            stored = stored_object_key(out, plan.object_id)
            if stored == plan.key:
                objects[i] = load_object(out, object_id=plan.object_id)
            elif (
                stored is None
                and plan.object_id in entries
                and (object_arrays_path(out, plan.object_id).is_file())
            ):  # written before objects carried keys: the manifest vouches for it
                objects[i] = load_object(out, entries[plan.object_id])
            elif object_arrays_path(out, plan.object_id).is_file():
                raise DatasetError(
                    f"{object_arrays_path(out, plan.object_id)} was made from another object "
                    f"(stored key {stored!r}, this config's {plan.key!r}): another config is "
                    f"writing into {out}; use another --out directory, or delete this one"
                )
        todo = [i for i, o in enumerate(objects) if o is None]
        for i in tqdm(todo, desc="objects", unit="obj", disable=not show_progress or not todo):
            objects[i] = plans[i].build()
    built = [o for o in objects if o is not None]
    if len(built) != len(plans):
        raise ValueError(f"{len(built)} prebuilt objects for a config of {len(plans)}")
    check_distinct_shapes(built)  # no two objects equal up to per-axis scale (design.md 4)
    manifest = build_manifest(config, built, total, num_shards)
    if existing is not None:
        check_compatible(existing, manifest, out)
    return DatasetPlan(manifest, built, [p.key for p in plans], existing is not None, requested)


def publish(plan: DatasetPlan, out: Path) -> dict:
    """Write the plan's missing object files, then the manifest, each once; returns the manifest.

    Of tasks publishing into one directory at once, the first creates each file and the others
    keep it (identical bytes for one config); a manifest made meanwhile from another config is
    refused.
    """
    if not out.is_dir():
        out.mkdir(parents=True)
    for obj, key in zip(plan.objects, plan.keys, strict=True):
        path = object_arrays_path(out, obj.object_id)
        if path.is_file() or not save_object(out, obj, key):
            stored = stored_object_key(out, obj.object_id)
            if stored != key and not (stored is None and plan.existing):
                raise DatasetError(
                    f"{path} was just written from another object (stored key {stored!r}, this "
                    f"config's {key!r}): another config is writing into {out}; use another "
                    "--out directory, or delete this one"
                )
    if not plan.existing and not write_manifest(out, plan.manifest):
        check_compatible(read_manifest(out), plan.manifest, out)
    return plan.manifest


def prepare(
    config: ml_collections.ConfigDict,
    out: Path,
    num_shards: int | None = None,
    show_progress: bool = True,
    prebuilt_objects: Sequence[ObjectModel] | None = None,
) -> tuple[dict, list[ObjectModel]]:
    """Build (or reload) the objects and write what is missing of them and the manifest.

    ``prebuilt_objects`` (the config's objects, built earlier) skips building them again.
    """
    plan = plan_dataset(config, out, num_shards, show_progress, prebuilt_objects)
    return publish(plan, out), plan.objects


def clean_leftovers(out: Path) -> list[Path]:
    """Remove the temporaries in ``out`` that are this process's or dead (render.tempfiles);
    those of live writers, other tasks sharing the directory, are left alone."""
    removed = []
    for folder in (out, out / "objects", out / "shards"):
        removed += remove_leftovers(folder)
    return removed
