"""Data-generation throughput, measured (a benchmark, not a test).

    python -m render.bench --config configs/data/paper.py --json bench.json [--shards N]
        [--workers N] [--rounds R] [--ray local|auto|ADDRESS|none]

Generates ``--shards`` of the config's real shards, spread evenly over the dataset (so over its
classes), ``--rounds`` times with one worker (each round followed at once by the bare renders
it is compared with) and once with the default number, and prints and writes:

- ``samples_per_s``: the whole pipeline with the default number of workers, writing included,
  from the call to the last shard on disk (worker start-up included);
- ``samples_per_s_1worker``: the same in one process (median over the rounds);
- ``render_only_per_s``: bare MuJoCo depth renders of the very same windows (object, pose,
  scale, crop intrinsics read back from the dataset), one process (median over the rounds);
- ``pipeline_vs_render``: the median over the rounds of each round's samples_per_s_1worker /
  render_only_per_s (a pair measured seconds apart, so a shared machine's drift cancels);
  ``rounds`` holds each round's three figures;
- ``workers_speedup``: samples_per_s / samples_per_s_1worker;
- ``samples_per_s_ray``: the same shards as Ray tasks (``--ray``, default ``local``: a Ray
  started here with the default number of CPUs), from the first task to the last shard on disk;
  ``ray_start_s`` is the time to start or join Ray, outside that figure; ``ray_same_bytes``
  whether its shards equal the local run's (null, with ``ray`` saying why, when not run);
- ``bytes_per_sample``: shard bytes on disk per sample;
- ``stage_ms``: per-sample milliseconds of each stage in the last one-worker round, and
  ``recrop_rate``.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from configs.loader import ConfigError, config_command_line, load_config
from render.dataset_plan import prepare
from render.generate import generate
from render.manifest import DatasetError, read_manifest
from render.objects import MeshFileError, ObjectSpecError
from render.shards import ShardReader, shard_name
from render.view_scene import ObjectViewRenderer


def bare_render_rate(root: Path, shards: list[int], objects: list) -> float:
    """Renders per second of the generated shards' exact windows with bare ``ObjectViewRenderer``s.

    Like the pipeline, each shard gets a renderer holding just the objects it shows.
    """
    size = read_manifest(root)["crop_size"]
    elapsed, count = 0.0, 0
    for k in shards:
        reader = ShardReader(root / "shards" / shard_name(k), size)
        len(reader)  # opens it and loads its meta
        meta = reader.meta
        indices = sorted({int(i) for i in meta["object_index"]})
        local = {k: i for i, k in enumerate(indices)}
        views = ObjectViewRenderer([objects[i] for i in indices], size)
        jobs = [
            (
                local[int(meta["object_index"][i])],
                meta["T_cam_obj"][i],
                meta["scale"][i],
                meta["K_crop"][i],
            )
            for i in range(len(meta["object_index"]))
        ]
        views.depth(*jobs[0])  # first frame outside the clock, as for a warm pipeline worker
        t0 = time.perf_counter()
        for job in jobs:
            views.depth(*job)
        elapsed += time.perf_counter() - t0
        count += len(jobs)
        views.close()
    return count / elapsed


def read_shard_meta(root: Path, shard: int) -> np.ndarray:
    """Object indices of the samples of one generated shard."""
    reader = ShardReader(root / "shards" / shard_name(shard), size=0)
    len(reader)
    return reader.meta["object_index"]


def directory_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in (root / "shards").glob("*.zip"))


def spread_shards(num_shards: int, count: int) -> list[int]:
    """``count`` shard indices spread evenly over ``range(num_shards)`` (so over all classes)."""
    count = max(1, min(count, num_shards))
    return sorted({round(k * (num_shards - 1) / max(count - 1, 1)) for k in range(count)})


def ray_available() -> bool:
    try:
        import ray  # noqa: F401
    except ImportError:
        return False
    return True


def run(
    config,
    shards: int,
    workers: int | None,
    ray_address: str | None = None,
    rounds: int = 3,
) -> dict:
    """Measure the config's pipeline on ``shards`` of its real shards spread over the dataset,
    one worker against bare renders in ``rounds`` pairs (with ``ray_address``, also as Ray
    tasks). Stage times (``stage_ms``) are the last round's (the first one's include loading
    the compiled kernels)."""
    work = Path(tempfile.mkdtemp(prefix="render-bench-"))
    try:
        t0 = time.perf_counter()
        manifest, objects = prepare(config, work / "objects-only", show_progress=True)
        build_s = time.perf_counter() - t0
        picked = spread_shards(manifest["num_shards"], shards)
        indices = ",".join(str(k) for k in picked)

        def generate_into(name: str, n_workers: int | None, **kwargs) -> tuple[Path, dict]:
            out = work / name
            shutil.copytree(work / "objects-only" / "objects", out / "objects")
            result = generate(
                config,
                out,
                workers=n_workers,
                shard_indices=indices,
                show_progress=True,
                prebuilt_objects=objects,
                **kwargs,
            )
            return out, result

        per_round = []
        for r in range(rounds):
            shutil.rmtree(work / f"one-{r - 1}", ignore_errors=True)  # the previous round's
            one_dir, one = generate_into(f"one-{r}", 1)
            render_rate = bare_render_rate(one_dir, picked, objects)
            per_round.append((one, render_rate))
        default_dir, default = generate_into("default", workers)
        ray_figures: dict = {"samples_per_s_ray": None, "ray_same_bytes": None, "ray": "not run"}
        if ray_address is not None:
            ray_dir, ray_run = generate_into("ray", workers, ray_address=ray_address)
            same = all(
                (ray_dir / "shards" / shard_name(k)).read_bytes()
                == (default_dir / "shards" / shard_name(k)).read_bytes()
                for k in picked
            )
            ray_figures = {
                "samples_per_s_ray": ray_run["samples_per_s"],
                "ray_start_s": ray_run["ray_start_s"],
                "ray_workers": ray_run["workers"],
                "ray_same_bytes": same,
                "ray": ray_address,
            }
        rounds_report = [
            {
                "samples_per_s_1worker": one["samples_per_s"],
                "render_only_per_s": rate,
                "pipeline_vs_render": one["samples_per_s"] / rate,
            }
            for one, rate in per_round
        ]

        def median(key: str) -> float:
            return float(np.median([r[key] for r in rounds_report]))

        n = one["samples"]  # the last round's: its stage times are warm
        stats = one["stats"]
        stage_ms = {k[:-2]: 1e3 * v / n for k, v in sorted(stats.items()) if k.endswith("_s")}
        shown = {int(k) for shard in picked for k in read_shard_meta(one_dir, shard)}
        classes = sorted({objects[k].class_name for k in shown})
        return {
            "samples": n,
            "shards": picked,
            "classes": classes,
            "workers": default["workers"],
            "samples_per_s": default["samples_per_s"],
            "samples_per_s_1worker": median("samples_per_s_1worker"),
            "render_only_per_s": median("render_only_per_s"),
            "pipeline_vs_render": median("pipeline_vs_render"),
            "workers_speedup": default["samples_per_s"] / median("samples_per_s_1worker"),
            "rounds": rounds_report,
            **ray_figures,
            "bytes_per_sample": directory_bytes(default_dir) / default["samples"],
            "stage_ms": stage_ms,
            "recrop_rate": stats.get("recrops", 0.0) / n,
            "object_build_s": build_s,
            "cpu_count": os.cpu_count(),
        }
    finally:
        shutil.rmtree(work, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    parser, rest, overrides = config_command_line("python -m render.bench", __doc__, argv)
    parser.add_argument("--json", default=None, help="write the figures here as JSON")
    parser.add_argument(
        "--shards",
        type=int,
        default=24,
        help="how many of the config's shards to generate, spread evenly",
    )
    parser.add_argument("--workers", type=int, default=None, help="default: all cores")
    parser.add_argument(
        "--rounds",
        type=int,
        default=3,
        help="one-worker runs, each paired with bare renders of its windows (medians reported)",
    )
    parser.add_argument(
        "--ray",
        default="local" if ray_available() else "none",
        help="also run the shards on Ray: local, auto, a cluster address, or none "
        "(default: local when Ray is installed)",
    )
    args = parser.parse_args(rest)
    try:
        if args.rounds < 1:
            raise ConfigError(f"--rounds {args.rounds}: must be an integer >= 1")
        config = load_config(args.config, overrides)
        ray_address = None if args.ray == "none" else args.ray
        report = run(config, args.shards, args.workers, ray_address, args.rounds)
    except (ConfigError, DatasetError, MeshFileError, ObjectSpecError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.ray == "none":
        report["ray"] = "not installed" if not ray_available() else "not run (--ray none)"
    text = json.dumps(report, indent=2, default=float)
    print(text)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    raise SystemExit(main())
