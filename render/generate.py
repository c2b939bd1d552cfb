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

import contextlib
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import ml_collections
from tqdm import tqdm

from configs.loader import ConfigError, config_command_line, load_config
from render.dataset_plan import (
    check_config,
    check_num_shards,
    clean_leftovers,
    is_int,
    plan_dataset,
    publish,
    shard_range,
)
from render.manifest import (
    MANIFEST,
    DatasetError,
    DatasetWriteError,
    read_manifest,
    write_error,
)
from render.objects import MeshFileError, ObjectModel, ObjectSpecError
from render.objects.spec import plan_objects
from render.shard_runners import ray_connect, run_pool, run_ray, write_shard
from render.shards import shard_name
from render.synth import SampleRenderer, num_samples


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
    if workers is not None and (not is_int(workers) or workers < 1):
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
            stats = run_ray(ray, config, out, todo, bar)
        elif workers == 1:
            renderer = SampleRenderer(config, objects)
            try:
                for k in todo:
                    write_shard(renderer, out, k, shard_range(k, total, n), bar.update)
            finally:
                renderer.close()
            stats = dict(renderer.stats)
        elif todo:
            stats = run_pool(config, out, todo, workers, bar)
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
