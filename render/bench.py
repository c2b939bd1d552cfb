"""Data-generation throughput, measured (a benchmark, not a test).

    python -m render.bench --config configs/data/paper.py --json bench.json [--samples N]

Runs the config's pipeline on ``--samples`` views spread over all of its objects (the config
with ``poses_per_object`` lowered to fit; per-sample work does not depend on the count), and
prints and writes:

- ``samples_per_s``: the whole pipeline with the default number of workers, writing included,
  from the call to the last shard on disk (worker start-up included);
- ``samples_per_s_1worker``: the same in one process;
- ``render_only_per_s``: bare MuJoCo depth renders of the very same windows (object, pose,
  scale, crop intrinsics read back from the dataset), one process, in the same run;
- ``pipeline_vs_render``: samples_per_s_1worker / render_only_per_s;
- ``workers_speedup``: samples_per_s / samples_per_s_1worker;
- ``bytes_per_sample``: shard bytes on disk per sample;
- ``stage_ms``: per-sample milliseconds of each stage in the one-worker run, and ``recrop_rate``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from dgcmjax.config import load_config, split_overrides
from render.dataset import open_dataset
from render.generate import generate, prepare
from render.view_scene import ObjectViewRenderer


def bare_render_rate(root: Path) -> float:
    """Renders per second of the dataset's exact windows with bare ``ObjectViewRenderer``s.

    Like the pipeline, each shard gets a renderer holding just the objects it shows.
    """
    ds = open_dataset(root)
    elapsed, count = 0.0, 0
    for shard in ds.shards:
        len(shard)  # opens it and loads its meta
        meta = shard.meta
        indices = sorted({int(k) for k in meta["object_index"]})
        local = {k: i for i, k in enumerate(indices)}
        views = ObjectViewRenderer([ds.objects[k] for k in indices], ds.size)
        jobs = [
            (
                local[int(meta["object_index"][i])],
                meta["T_cam_obj"][i],
                meta["scale"][i],
                meta["K_crop"][i],
            )
            for i in range(len(meta["object_index"]))
        ]
        views.depth(*jobs[0])  # first frame outside the clock, as for the pipeline's warm worker
        t0 = time.perf_counter()
        for job in jobs:
            views.depth(*job)
        elapsed += time.perf_counter() - t0
        count += len(jobs)
        views.close()
    return count / elapsed


def directory_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in (root / "shards").glob("*.zip"))


def run(config, samples: int, workers: int | None, keep: Path | None = None) -> dict:
    work = Path(tempfile.mkdtemp(prefix="render-bench-"))
    try:
        # Build the objects once (not timed), then size the run to `samples` views.
        t0 = time.perf_counter()
        _, objects = prepare(config, work / "objects-only", show_progress=True)
        build_s = time.perf_counter() - t0
        num_objects_hint = len(objects)
        per_object = max(1, round(samples / (num_objects_hint * config.scales_per_pose)))
        with config.unlocked():
            config.poses_per_object = per_object
            config.samples_per_shard = min(config.samples_per_shard, 20 * config.scales_per_pose)
        results = {}
        for name, n_workers in (("one", 1), ("default", workers)):
            out = work / name
            shutil.copytree(work / "objects-only" / "objects", out / "objects")
            results[name] = generate(
                config, out, workers=n_workers, show_progress=True, prebuilt_objects=objects
            )
        render_rate = bare_render_rate(work / "one")
        one, default = results["one"], results["default"]
        n = one["samples"]
        stats = one["stats"]
        stage_ms = {k[:-2]: 1e3 * v / n for k, v in sorted(stats.items()) if k.endswith("_s")}
        report = {
            "config": config.objects,
            "samples": n,
            "objects": num_objects_hint,
            "poses_per_object": per_object,
            "workers": default["workers"],
            "samples_per_s": default["samples_per_s"],
            "samples_per_s_1worker": one["samples_per_s"],
            "render_only_per_s": render_rate,
            "pipeline_vs_render": one["samples_per_s"] / render_rate,
            "workers_speedup": default["samples_per_s"] / one["samples_per_s"],
            "bytes_per_sample": directory_bytes(work / "default") / default["samples"],
            "stage_ms": stage_ms,
            "recrop_rate": stats.get("recrops", 0.0) / n,
            "object_build_s": build_s,
            "cpu_count": os.cpu_count(),
        }
        if keep is not None:
            shutil.copytree(work / "default", keep, dirs_exist_ok=True)
        return report
    finally:
        shutil.rmtree(work, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    rest, overrides = split_overrides(argv)
    parser = argparse.ArgumentParser(
        prog="python -m render.bench",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--config", required=True)
    parser.add_argument("--json", default=None, help="write the figures here as JSON")
    parser.add_argument("--samples", type=int, default=4000, help="views per measured run")
    parser.add_argument("--workers", type=int, default=None, help="default: all cores")
    args = parser.parse_args(rest)
    config = load_config(args.config, overrides)
    report = run(config, args.samples, args.workers)
    text = json.dumps(report, indent=2, default=float)
    print(text)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    raise SystemExit(main())
