"""The accelerator run: the paper's data and network, trained in bfloat16 for a few minutes.

    python scripts/accelerator_run.py OUT [--smoke] [--minutes M] [--workers W]

(``scripts/accelerator_run.sh`` installs the carried wheels first and calls this.) Stages, each
a command of this project, their output in ``OUT/``:

1. ``render.generate`` of configs/data/paper.py into ``OUT/data`` with every core (MuJoCo EGL);
2. ``dgcmjax.commands.bench_train`` of configs/train/paper_gpu.py (``OUT/bench.json``): step time,
   pairs/s, model FLOPs utilisation against the device's bfloat16 peak and against a matmul in the
   same run, the loader at one and at W worker processes;
3. ``train.py`` for as many steps as fit in M minutes at the slower of the measured step and
   loader rates (``OUT/run``; held-out evaluation at the last step);
4. ``dgcmjax.commands.export_model`` to ``OUT/model.npz``; then ``OUT/summary.json``.

``--smoke`` runs the same stages on the smoke configs (a tiny network at 64 px, bfloat16): minutes
on a CPU, to check the run before it goes to an accelerator.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def stage(name: str, command: list[str], timings: dict[str, float]) -> None:
    """Run one stage's command from the repository root; stop the run if it fails."""
    print(f"accelerator_run: {name}: {' '.join(command)}", flush=True)
    t = time.perf_counter()
    done = subprocess.run(command, cwd=REPO)
    timings[f"{name}_s"] = round(time.perf_counter() - t, 1)
    if done.returncode:
        raise SystemExit(f"accelerator_run: {name} failed (exit {done.returncode})")


def last_heldout(run: Path) -> dict[str, float]:
    """The held-out metrics of the run's last evaluation (metrics.jsonl)."""
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    held = [r for r in rows if "heldout/retrieval_accuracy" in r]
    train = [r for r in rows if "train/pairs_per_s" in r]
    return {
        "step": held[-1]["step"],
        "retrieval_accuracy": held[-1]["heldout/retrieval_accuracy"],
        "vdnoc_error": held[-1]["heldout/vdnoc_error"],
        "training_pairs_per_s": train[-1]["train/pairs_per_s"],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="scripts/accelerator_run.sh",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("out", type=Path)
    parser.add_argument("--smoke", action="store_true", help="smoke configs, for a CPU")
    parser.add_argument("--minutes", type=float, default=None, help="training time (3; smoke 0.3)")
    parser.add_argument("--workers", type=int, default=os.cpu_count(), help="data processes")
    args = parser.parse_args(argv)
    minutes = args.minutes if args.minutes is not None else (0.3 if args.smoke else 3.0)
    if minutes <= 0 or args.workers < 1:
        parser.error("--minutes must be positive and --workers at least 1")
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    python = sys.executable
    if args.smoke:
        data = ["--config", "configs/data/smoke.py", "--config.crop_size=64"]
        data += ["--config.instances_per_class=3", "--config.poses_per_object=6"]
        train = ["--config", "configs/train/smoke.py", "--config.compute_dtype=bfloat16"]
        train += [f"--config.loader_workers={min(2, args.workers)}"]
    else:
        data = ["--config", "configs/data/paper.py"]
        train = ["--config", "configs/train/paper_gpu.py"]
        train += [f"--config.loader_workers={max(1, args.workers - 2)}"]
    train += [f"--config.data.dir={out / 'data'}"]
    timings: dict[str, float] = {}
    stage(
        "generate",
        [python, "-m", "render.generate", *data, "--out", str(out / "data")]
        + ["--workers", str(args.workers)],
        timings,
    )
    stage(
        "bench",
        [python, "-m", "dgcmjax.commands.bench_train", *train, "--steps", "5", "--rounds", "2"]
        + ["--loader-workers", str(max(1, args.workers - 2)), "--json", str(out / "bench.json")],
        timings,
    )
    bench = json.loads((out / "bench.json").read_text())
    pairs = bench["config"]["pairs_per_batch"]
    seconds_a_step = max(bench["step_seconds"], pairs / bench["loader_pairs_per_s_workers"])
    steps = max(2, int(minutes * 60 / seconds_a_step))
    schedule = [f"--config.steps={steps}", f"--config.eval_every={steps}"]
    schedule += [f"--config.checkpoint_every={steps}", f"--config.log_every={max(1, steps // 20)}"]
    stage(
        "train",
        [python, "train.py", *train, *schedule, "--workdir", str(out / "run")],
        timings,
    )
    stage(
        "export",
        [python, "-m", "dgcmjax.commands.export_model", "--workdir", str(out / "run"), "--out"]
        + [str(out / "model.npz")],
        timings,
    )
    summary = {
        "smoke": args.smoke,
        "device_kind": bench["device_kind"],
        "devices": bench["devices"],
        "compute_dtype": bench["compute_dtype"],
        "pairs_per_batch": pairs,
        "pairs_per_s": bench["pairs_per_s"],
        "step_seconds": bench["step_seconds"],
        "gflop_per_pair": bench["gflop_per_pair"],
        "achieved_gflops": bench["achieved_gflops"],
        "peak_bf16_tflops": bench["peak_bf16_tflops"],
        "mfu_vs_peak": bench["mfu_vs_peak"],
        "matmul_gflops": bench["matmul_gflops"],
        "mfu_vs_matmul": bench["roofline_fraction"],
        "loader_pairs_per_s": bench["loader_pairs_per_s"],
        "loader_workers": bench["loader_workers"],
        "loader_pairs_per_s_workers": bench["loader_pairs_per_s_workers"],
        "loader_workers_speedup": bench["loader_workers_speedup"],
        "training_minutes": minutes,
        "training_steps": steps,
        "heldout": last_heldout(out / "run"),
        "model": str(out / "model.npz"),
        "timings": timings,
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
