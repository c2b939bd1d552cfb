"""Making shards: one in this process (:func:`write_shard`), a pool of worker processes, or Ray
tasks (a task whose worker or node dies runs again). Shard k is a pure function of (config, k)."""

import contextlib
import json
import multiprocessing as mp
import os
import queue as queue_module
import time
from collections.abc import Callable
from concurrent import futures
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import ml_collections
from tqdm import tqdm

from configs.loader import ConfigError
from render.dataset_plan import shard_range
from render.lifetime import die_with
from render.manifest import (
    DatasetWriteError,
    StoredObjects,
    read_manifest,
)
from render.shards import ShardWriter, encode_images, sample_meta, shard_name
from render.synth import SampleRenderer
from render.tempfiles import TEMP_MARK, removable

# Mesa's llvmpipe rasterises in the calling thread: workers are processes, and rasteriser threads
# would only contend with them for the same cores (0 measured fastest, also for one process).
os.environ.setdefault("LP_NUM_THREADS", "0")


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


def _init_worker(config_dict: dict, out: str, queue, owner: int) -> None:
    die_with(owner)  # a killed generate leaves no renderer behind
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


def run_pool(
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
        workers,
        ctx,
        initializer=_init_worker,
        initargs=(config.to_dict(), str(out), queue, os.getpid()),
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


def run_ray(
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
