"""Generate a sharded synthetic dataset.

    python -m render.generate --config configs/data/smoke.py --out DIR [--workers N]
        [--num-shards N --shard-index K] [--ray local|auto|ADDRESS] [--print-shards]
        [--config.<field>=<value> ...]

Shard k is a pure function of (config, k): a cluster array job runs ``--shard-index $TASK_ID``
with the same ``--num-shards`` on every machine into a shared directory
(scripts/slurm_generate.sbatch does it for Slurm), or ``--ray`` runs the shards as Ray tasks.
Tasks may share the directory and start at once (render.tempfiles). A rerun skips complete
shards (a shard file exists only once it is complete) and removes dead runs' leftovers. Exit
status: 0 done, 2 refused input (one line on stderr, nothing written), 1 a write failed (a full
disk; one line, no temporaries left).
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing as mp
import os
import queue as queue_module
import sys
import time
from collections.abc import Callable, Sequence
from concurrent import futures
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

import ml_collections
import numpy as np
from tqdm import tqdm

from configs.loader import ConfigError, config_command_line, config_to_json, load_config
from render.manifest import (
    MANIFEST,
    DatasetError,
    DatasetWriteError,
    StoredObjects,
    build_manifest,
    check_compatible,
    load_object,
    object_arrays_path,
    read_manifest,
    save_object,
    stored_object_key,
    write_error,
    write_manifest,
)
from render.objects import MeshFileError, ObjectModel, ObjectSpecError
from render.objects.similarity import check_distinct_shapes
from render.objects.spec import plan_objects
from render.shards import ShardWriter, encode_images, sample_meta, shard_name
from render.synth import SampleRenderer, num_samples
from render.tempfiles import TEMP_MARK, removable, remove_leftovers
from render.ziparchive import MAX_MEMBERS

# Mesa's llvmpipe rasterises in the calling thread: workers are processes, and rasteriser threads
# would only contend with them for the same cores (0 measured fastest, also for one process).
os.environ.setdefault("LP_NUM_THREADS", "0")


def shard_range(k: int, total: int, num_shards: int) -> range:
    per = -(-total // num_shards)
    return range(k * per, min((k + 1) * per, total))


def default_num_shards(config: ml_collections.ConfigDict, total: int) -> int:
    return max(1, -(-total // config.samples_per_shard))


def _is_int(value: object) -> bool:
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
        need(_is_int(config[field]) and config[field] >= 1, field, "must be an integer >= 1")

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

    need(_is_int(config.seed) and config.seed >= 0, "seed", "must be an integer >= 0")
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
        need(_is_int(value) and value >= 1, f"camera.{key}", "must be an integer >= 1 (pixels)")
    need(
        _is_int(config.crop_size) and 8 <= config.crop_size <= 4096,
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
    need(_is_int(level) and 0 <= level <= 9, "compress_level", "must be an integer 0-9")


def check_num_shards(num_shards: object, total: int, samples_per_shard: int) -> int:
    """A shard count that gives every shard at least one of the ``total`` samples.

    Raises:
        ConfigError: naming the count and a valid one.
    """
    if num_shards is None:
        return max(1, -(-total // samples_per_shard))
    if not _is_int(num_shards) or num_shards < 1:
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


def write_shard(
    renderer: SampleRenderer,
    out: Path,
    k: int,
    samples: range,
    on_progress: Callable[[int], None] | None = None,
) -> Path:
    """Render and write shard ``k`` (samples ``samples``) atomically; returns its path."""
    cfg = renderer.config
    path = out / "shards" / shard_name(k)
    renderer.use_objects(renderer.objects_of(samples))
    writer = ShardWriter(
        path, {"shard": k, "first": samples.start, "stop": samples.stop}, cfg.compress_level
    )
    try:
        for start in range(samples.start, samples.stop, RENDER_BATCH):
            batch = range(start, min(start + RENDER_BATCH, samples.stop))
            rendered = renderer.render_batch(batch)
            t = time.perf_counter()
            for g, sample in zip(batch, rendered, strict=True):
                writer.add(g, encode_images(sample, cfg.depth_resolution_m), sample_meta(sample, g))
            renderer.stats["write_s"] += time.perf_counter() - t
            if on_progress is not None:
                on_progress(len(batch))
        t = time.perf_counter()
        writer.commit()
        renderer.stats["write_s"] += time.perf_counter() - t
    except BaseException:
        writer.abort()
        raise
    return path


# -- worker processes ---------------------------------------------------------------------------
_worker: dict = {}
RENDER_BATCH = 16  # samples rendered together (render.synth.SampleRenderer.render_batch)


def _init_worker(config_dict: dict, out: str, queue) -> None:
    os.environ.setdefault("MUJOCO_GL", "egl")
    config = ml_collections.ConfigDict(config_dict)
    manifest = read_manifest(Path(out))
    objects = StoredObjects(Path(out), manifest["objects"])
    _worker.update(
        renderer=SampleRenderer(config, objects),
        out=Path(out),
        queue=queue,
        total=manifest["num_samples"],
        num_shards=manifest["num_shards"],
    )


def _run_shard(k: int) -> dict:
    w = _worker
    renderer: SampleRenderer = w["renderer"]
    renderer.stats.clear()
    pending = [0]

    def tick(n: int) -> None:
        pending[0] += n
        if pending[0] >= 8:
            w["queue"].put(pending[0])
            pending[0] = 0

    write_shard(renderer, w["out"], k, shard_range(k, w["total"], w["num_shards"]), tick)
    w["queue"].put(pending[0])
    return dict(renderer.stats)


def _run_pool(
    config: ml_collections.ConfigDict, out: Path, todo: list[int], workers: int, bar: tqdm
) -> dict[str, float]:
    """Render ``todo`` on ``workers`` processes; re-raises the first failed shard's error once
    the shards in flight are done, and a worker that dies (killed, out of memory) is a
    :class:`DatasetWriteError` rather than a hang."""
    # A fork server: workers start as forks of a clean process that has already imported
    # this module (no GL state inherited from the caller, no re-import per worker).
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(["render.generate"])
    queue = ctx.Queue()
    stats: dict[str, float] = {}
    executor = ProcessPoolExecutor(
        workers, ctx, initializer=_init_worker, initargs=(config.to_dict(), str(out), queue)
    )
    try:
        pending = {executor.submit(_run_shard, k) for k in todo}
        while pending:
            done, pending = futures.wait(pending, timeout=0.2, return_when=futures.FIRST_COMPLETED)
            with contextlib.suppress(queue_module.Empty):
                while True:
                    bar.update(queue.get_nowait())
            for future in done:
                for key, value in future.result().items():  # raises the shard's error
                    stats[key] = stats.get(key, 0.0) + value
        with contextlib.suppress(queue_module.Empty):
            while True:
                bar.update(queue.get(timeout=0.05))
    except BrokenProcessPool as err:
        raise DatasetWriteError(
            f"a worker process rendering into {out} died (killed, or out of memory?): rerun the "
            "same command: complete shards are kept, the dead workers' temporaries are removed"
        ) from err
    finally:
        executor.shutdown(wait=True, cancel_futures=True)
    return stats


# -- Ray ----------------------------------------------------------------------------------------
RAY_RETRIES = 3  # a shard task whose worker or node dies is run again this many times
_ray_worker: dict = {}


def _ray_render_shard(config_dict: dict, out: str, k: int) -> tuple[dict[str, float], int]:
    """A Ray task: render and write shard ``k``; returns the stage timings and its sample count.

    The worker process keeps its renderer between tasks of one dataset. A shard already on disk
    (a retry after its commit) is left as it is; a temporary of this shard whose writer died on
    this machine (the attempt being retried) is removed first.
    """
    os.environ.setdefault("MUJOCO_GL", "egl")
    root = Path(out)
    key = (out, json.dumps(config_dict, sort_keys=True, default=list))
    if _ray_worker.get("key") != key:
        if "renderer" in _ray_worker:
            _ray_worker.pop("renderer").close()
        manifest = read_manifest(root)
        config = ml_collections.ConfigDict(config_dict)
        _ray_worker.update(
            key=key,
            renderer=SampleRenderer(config, StoredObjects(root, manifest["objects"])),
            total=manifest["num_samples"],
            num_shards=manifest["num_shards"],
        )
    w = _ray_worker
    samples = shard_range(k, w["total"], w["num_shards"])
    path = root / "shards" / shard_name(k)
    if path.is_file():
        return {}, len(samples)
    for tmp in path.parent.glob(f"{path.name}{TEMP_MARK}*"):
        if removable(tmp):
            tmp.unlink(missing_ok=True)
    renderer: SampleRenderer = w["renderer"]
    renderer.stats.clear()
    write_shard(renderer, root, k, samples)
    return dict(renderer.stats), len(samples)


def ray_connect(address: str, workers: int | None) -> tuple[object, bool]:
    """``(ray, started)``: Ray connected to ``address`` (``local``: a new Ray on this machine
    with ``workers`` CPUs, default all; ``auto``: the running cluster; else a cluster address).
    ``started`` says whether this call connected (and should ``ray.shutdown()``).

    Raises:
        ConfigError: Ray is not installed, or there is no cluster at ``address``.
    """
    try:
        import ray
    except ImportError as err:
        raise ConfigError(
            f"--ray {address}: Ray is not installed; pip install 'dgcmjax[ray]'"
        ) from err
    if ray.is_initialized():
        return ray, False
    env = {k: os.environ.get(k, v) for k, v in (("MUJOCO_GL", "egl"), ("LP_NUM_THREADS", "0"))}
    options = {
        "runtime_env": {"env_vars": env},
        "include_dashboard": False,
        "log_to_driver": False,
    }
    try:
        if address == "local":
            ray.init(num_cpus=workers or os.cpu_count() or 1, **options)
        else:
            ray.init(address=address, **options)
    except (ConnectionError, RuntimeError, ValueError) as err:
        raise ConfigError(
            f"--ray {address}: cannot connect to a Ray cluster ({err}); start one with "
            "`ray start --head` on this machine, give its address, or use --ray local"
        ) from err
    return ray, True


def _run_ray(
    ray, config: ml_collections.ConfigDict, out: Path, todo: list[int], bar: tqdm
) -> dict[str, float]:
    """Render ``todo`` as Ray tasks (one a shard, retried when a worker dies); stops at the
    first task that raises, cancelling the rest, and re-raises its error."""
    task = ray.remote(num_cpus=1, max_retries=RAY_RETRIES)(_ray_render_shard)
    config_dict = config.to_dict()
    pending = [task.remote(config_dict, str(out.resolve()), k) for k in todo]
    stats: dict[str, float] = {}
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1, timeout=1.0)
            for ref in done:
                shard_stats, count = ray.get(ref)
                for key, value in shard_stats.items():
                    stats[key] = stats.get(key, 0.0) + value
                bar.update(count)
    except ray.exceptions.RayTaskError as err:
        for ref in pending:
            ray.cancel(ref, force=True)
        cause = err.cause if isinstance(getattr(err, "cause", None), BaseException) else err
        raise cause from None
    return stats


def generate(
    config: ml_collections.ConfigDict,
    out: str | os.PathLike,
    workers: int | None = None,
    num_shards: int | None = None,
    shard_indices: str | None = None,
    show_progress: bool = True,
    prebuilt_objects: Sequence[ObjectModel] | None = None,
    ray_address: str | None = None,
) -> dict:
    """Generate the requested shards of a dataset; returns timing and counts.

    Many calls (processes, machines) may write one directory at once: objects and the manifest
    are written once by whichever gets there first, each shard is written whole, and a call
    removes only its own or dead writers' temporaries (render.tempfiles). A directory that
    already holds the complete dataset is accepted without writing anything.

    Args:
        config: a data config (configs/data/*.py).
        out: dataset directory (created; resumed when it exists).
        workers: processes rendering shards (default: all cores).
        num_shards: how many shards the dataset has (default: from ``samples_per_shard``).
        shard_indices: which shards this call makes (``"K"``, ``"0,3"``, ``"0-9"``; default all).
        prebuilt_objects: the config's objects if already built (skips building them).
        ray_address: render the shards as Ray tasks instead of local processes: ``local`` (a
            Ray started on this machine with ``workers`` CPUs), ``auto`` (the running cluster)
            or a cluster address; the shards are the same bytes.
    """
    out = Path(out)
    if workers is not None and (not _is_int(workers) or workers < 1):
        raise ConfigError(
            f"--workers {workers}: must be an integer >= 1 (leave it out for all cores)"
        )
    plan = plan_dataset(config, out, num_shards, show_progress, prebuilt_objects, shard_indices)
    manifest, objects = plan.manifest, plan.objects
    total, n = manifest["num_samples"], manifest["num_shards"]
    todo = [k for k in plan.shards if not (out / "shards" / shard_name(k)).is_file()]
    ray, ray_started, ray_start_s = None, False, 0.0
    if ray_address is not None and todo:  # connect before writing: no cluster is bad input
        t = time.perf_counter()
        ray, ray_started = ray_connect(ray_address, workers)
        ray_start_s = time.perf_counter() - t
        workers = int(ray.cluster_resources().get("CPU", 1))
    else:
        workers = max(1, min(workers or os.cpu_count() or 1, len(todo) or 1))
    count = sum(len(shard_range(k, total, n)) for k in todo)
    # Longest first (cost ~ vertices rendered), so no worker is left with a big shard at the end.
    per_object = config.poses_per_object * config.scales_per_pose
    vertices = [len(o.mesh.vertices) for o in objects]
    todo.sort(key=lambda k: -sum(vertices[g // per_object] for g in shard_range(k, total, n)))
    stats: dict[str, float] = {}
    bar = tqdm(
        total=count, desc="samples", unit="sample", smoothing=0.05, disable=not show_progress
    )
    t0 = time.perf_counter()
    try:
        if todo or not plan.existing:
            try:
                publish(plan, out)
                clean_leftovers(out)
            except OSError as err:
                raise write_error(err, out) from err
            t0 = time.perf_counter()
        if ray is not None:
            stats = _run_ray(ray, config, out, todo, bar)
        elif workers == 1:
            renderer = SampleRenderer(config, objects)
            try:
                for k in todo:
                    write_shard(renderer, out, k, shard_range(k, total, n), bar.update)
            finally:
                renderer.close()
            stats = dict(renderer.stats)
        elif todo:
            stats = _run_pool(config, out, todo, workers, bar)
    except BaseException as err:
        with contextlib.suppress(OSError):
            clean_leftovers(out)  # the pool's workers are gone: their temporaries are dead
        if isinstance(err, OSError):
            raise write_error(err, out) from err
        raise
    finally:
        bar.close()
        if ray_started:
            ray.shutdown()
    elapsed = time.perf_counter() - t0
    if ray is not None:  # dead attempts of retried tasks on this machine
        with contextlib.suppress(OSError):
            clean_leftovers(out)
    return {
        "samples": count,
        "shards": len(todo),
        "workers": workers,
        "seconds": elapsed,
        "samples_per_s": count / elapsed if elapsed > 0 else 0.0,
        "stats": stats,
        "ray_start_s": ray_start_s,
    }


def count_shards(
    config: ml_collections.ConfigDict, out: Path, num_shards: int | None = None
) -> tuple[int, int]:
    """``(samples, shards)`` of the dataset ``config`` makes in ``out`` (its manifest's when
    there is one), found without building objects or writing anything."""
    check_config(config)
    if (out / MANIFEST).is_file():
        existing = read_manifest(out)
        num_shards = existing["num_shards"] if num_shards is None else num_shards
    plans = plan_objects(
        config.objects, config.instances_per_class, config.seed, config.point_spacing_m
    )
    total = num_samples(config, len(plans))
    return total, check_num_shards(num_shards, total, config.samples_per_shard)


def main(argv: Sequence[str] | None = None) -> int:
    parser, rest, overrides = config_command_line("python -m render.generate", __doc__, argv)
    parser.add_argument("--out", required=True, help="dataset directory (resumed if it exists)")
    parser.add_argument("--workers", type=int, default=None, help="processes (default: cores)")
    parser.add_argument("--num-shards", type=int, default=None, help="shards in the dataset")
    parser.add_argument("--shard-index", default=None, help="only these shards: K, K1,K2, A-B")
    parser.add_argument(
        "--ray",
        default=None,
        metavar="ADDRESS",
        help="render shards as Ray tasks: local (start Ray here), auto (the running cluster) "
        "or a cluster address; needs the [ray] extra",
    )
    parser.add_argument(
        "--print-shards",
        action="store_true",
        help="print the dataset's shard count and exit (nothing is built or written)",
    )
    args = parser.parse_args(rest)
    try:
        config = load_config(args.config, overrides)
        if args.print_shards:
            print(count_shards(config, Path(args.out), args.num_shards)[1])
            return 0
        summary = generate(
            config,
            args.out,
            args.workers,
            args.num_shards,
            args.shard_index,
            ray_address=args.ray,
        )
    except DatasetWriteError as err:  # the machine failed (a full disk), not the input
        print(f"error: {err}", file=sys.stderr)
        return 1
    except (ConfigError, DatasetError, MeshFileError, ObjectSpecError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    where = f" on Ray ({args.ray})" if args.ray else ""
    print(
        f"{summary['samples']} samples in {summary['shards']} shards with {summary['workers']} "
        f"worker(s){where}: {summary['seconds']:.1f} s, {summary['samples_per_s']:.1f} samples/s -> "
        f"{args.out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
