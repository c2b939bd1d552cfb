"""The accelerator run: the paper's data and network, trained in bfloat16 within one call's limit.

    python scripts/accelerator_run.py OUT [--smoke] [--minutes M] [--work DIR] [--workers W]

(``scripts/accelerator_run.sh`` installs the carried wheels first and calls this.) Everything
bulky (the dataset, checkpoints, the compilation cache, the full model) goes under ``--work``
(default ``/tmp/dgcm-accelerator``); ``OUT`` ends with at most 8 flat files of at most 16 MiB,
what a lent accelerator machine hands back: ``summary.json`` (rewritten after every stage, so a
kill keeps what was done), ``bench.json``, ``metrics.jsonl``, ``run.log`` and the trained model
as float16 kernels in parts (``model.part-K-of-N.npz``; ``python -m
dgcmjax.commands.export_model --join OUT/model.part-*.npz --out model.npz`` joins them).

Stages, each a command of this project: ``render.generate`` of configs/data/paper.py with every
core; ``dgcmjax.commands.bench_train`` of configs/train/paper_gpu.py (the step on staged batches
and fed by the device pipeline, the pipeline alone, a bf16 matmul in the same run, the host
loader); ``train.py`` for as many steps as fit; the export. The budget is the whole call: ``M``
minutes (default 10) less a 60 s margin, from which generation, the bench (compilation
included; the persistent compilation cache lets training reuse it), and a reserve for training's
start, its final evaluation, checkpoint and export are taken before the steps are counted.

``--smoke`` runs the same stages on the smoke configs (a tiny network at 64 px, bfloat16): minutes
on a CPU, to check the run before it goes to an accelerator.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from render.tempfiles import replace_atomic  # noqa: E402

MARGIN_S = 60.0  # left unused under the call's limit
MAX_FILE_MB = 15.5  # what comes back: files of at most 16 MiB
PAPER_PAIRS_PER_EPOCH = 166_100  # configs/train/paper.py: one pass over the views as anchors


class Run:
    """The run's clock, its summary (rewritten after every stage) and its log."""

    def __init__(self, out: Path, limit_s: float) -> None:
        self.out, self.start, self.limit_s = out, time.monotonic(), limit_s
        self.summary: dict = {"limit_s": limit_s, "margin_s": MARGIN_S, "stages": {}}
        self.log = open(out / "run.log", "a")  # noqa: SIM115

    def left_s(self) -> float:
        """Seconds left before the margin."""
        return self.limit_s - MARGIN_S - (time.monotonic() - self.start)

    def save(self, **fields) -> None:
        self.summary.update(fields)
        self.summary["elapsed_s"] = round(time.monotonic() - self.start, 1)
        replace_atomic(
            self.out / "summary.json", (json.dumps(self.summary, indent=1) + "\n").encode()
        )

    def stage(self, name: str, command: list[str], env: dict[str, str]) -> None:
        """Run one stage's command from the repository root, its output to stdout and the log."""
        print(f"accelerator_run: {name}: {' '.join(command)}", flush=True)
        self.log.write(f"== {name}: {' '.join(command)}\n")
        t = time.monotonic()
        with subprocess.Popen(
            command, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        ) as p:
            for line in p.stdout:
                sys.stdout.write(line)
                self.log.write(line)
        self.log.flush()
        self.summary["stages"][name] = {
            "seconds": round(time.monotonic() - t, 1),
            "exit": p.returncode,
        }
        self.save()
        if p.returncode:
            raise SystemExit(f"accelerator_run: {name} failed (exit {p.returncode})")

    def close(self) -> None:
        self.log.close()
        log = self.out / "run.log"
        limit = int(MAX_FILE_MB * 2**20)
        if log.stat().st_size > limit:  # keep the end, where the figures are
            data = log.read_bytes()[-limit:]
            replace_atomic(log, data)


def training_figures(run: Path, bench: dict) -> dict:
    """The training run's own rate and MFU (all FLOPs, and without the structural zeros), from
    its metrics.jsonl (the first log line, which holds the compilation, left out), and its last
    held-out evaluation."""
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    rates = [r["train/pairs_per_s"] for r in rows if "train/pairs_per_s" in r][1:]
    held = [r for r in rows if "heldout/retrieval_accuracy" in r]
    rate = sorted(rates)[len(rates) // 2] if rates else None
    figures = {"training_pairs_per_s": rate}
    peak = bench["peak_bf16_tflops"]
    for suffix, gflop in (
        ("", bench["gflop_per_pair"]),
        ("_useful", bench["gflop_per_pair_useful"]),
    ):
        if rate:
            achieved = rate * gflop * 1e9
            figures[f"training_mfu{suffix}_vs_matmul"] = achieved / (bench["matmul_gflops"] * 1e9)
            figures[f"training_mfu{suffix}_vs_peak"] = achieved / (peak * 1e12) if peak else None
    if held:
        figures["heldout"] = {
            "step": held[-1]["step"],
            "retrieval_accuracy": held[-1]["heldout/retrieval_accuracy"],
            "vdnoc_error": held[-1]["heldout/vdnoc_error"],
        }
    return figures


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="scripts/accelerator_run.sh",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("out", type=Path)
    parser.add_argument("--smoke", action="store_true", help="smoke configs, for a CPU")
    parser.add_argument("--minutes", type=float, default=10.0, help="the whole call's limit")
    parser.add_argument("--work", type=Path, default=Path("/tmp/dgcm-accelerator"))
    parser.add_argument("--workers", type=int, default=os.cpu_count(), help="data processes")
    parser.add_argument(
        "--reserve-s", type=float, default=None, help="training's start, evaluation, export"
    )
    args = parser.parse_args(argv)
    if args.minutes <= 0 or args.workers < 1:
        parser.error("--minutes must be positive and --workers at least 1")
    out, work = args.out.resolve(), args.work.resolve()
    if work == out or work.is_relative_to(out):
        parser.error("--work must lie outside OUT (OUT holds only what comes back)")
    out.mkdir(parents=True, exist_ok=True)
    work.mkdir(parents=True, exist_ok=True)
    run = Run(out, args.minutes * 60)
    env = {
        **os.environ,
        "JAX_COMPILATION_CACHE_DIR": str(work / "jax-cache"),
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
        "PYTHONUNBUFFERED": "1",
    }
    python = sys.executable
    if args.smoke:
        data = ["--config", "configs/data/smoke.py", "--config.crop_size=64"]
        data += ["--config.instances_per_class=3", "--config.poses_per_object=6"]
        train = ["--config", "configs/train/smoke.py", "--config.compute_dtype=bfloat16"]
        reserve = 45.0
    else:
        data = ["--config", "configs/data/paper.py"]
        train = ["--config", "configs/train/paper_gpu.py"]
        reserve = 120.0
    reserve = args.reserve_s if args.reserve_s is not None else reserve
    train += [f"--config.data.dir={work / 'data'}"]
    run.save(smoke=args.smoke, stage="generate")
    run.stage(
        "generate",
        [python, "-m", "render.generate", *data, "--out", str(work / "data")]
        + ["--workers", str(args.workers)],
        env,
    )
    run.save(stage="bench")
    run.stage(
        "bench",
        [python, "-m", "dgcmjax.commands.bench_train", *train, "--steps", "5", "--rounds", "2"]
        + ["--loader-workers", str(max(1, args.workers - 2)), "--json", str(out / "bench.json")],
        env,
    )
    bench = json.loads((out / "bench.json").read_text())
    pairs = bench["config"]["pairs_per_batch"]
    step_s = pairs / bench["pairs_per_s_device_pipeline"]
    train_s = run.left_s() - reserve
    steps = max(2, int(train_s / step_s))
    epochs = steps * pairs / PAPER_PAIRS_PER_EPOCH
    run.save(
        stage="train",
        device_kind=bench["device_kind"],
        devices=bench["devices"],
        compute_dtype=bench["compute_dtype"],
        pairs_per_batch=pairs,
        gflop_per_pair=bench["gflop_per_pair"],
        gflop_per_pair_useful=bench["gflop_per_pair_useful"],
        pairs_per_s_staged=bench["pairs_per_s"],
        pairs_per_s_device_pipeline=bench["pairs_per_s_device_pipeline"],
        device_pipeline_pairs_per_s=bench["device_pipeline_pairs_per_s"],
        input_headroom=bench["input_headroom"],
        loader_pairs_per_s=bench["loader_pairs_per_s"],
        matmul_gflops=bench["matmul_gflops"],
        peak_bf16_tflops=bench["peak_bf16_tflops"],
        mfu_vs_matmul=bench["roofline_fraction"],
        mfu_vs_peak=bench["mfu_vs_peak"],
        mfu_useful_vs_matmul=bench["mfu_useful_vs_matmul"],
        mfu_useful_vs_peak=bench["mfu_useful_vs_peak"],
        training_steps=steps,
        training_seconds_planned=round(steps * step_s, 1),
        epochs_trained=epochs,
        epochs_paper=35,
    )
    schedule = [f"--config.steps={steps}", f"--config.eval_every={steps}"]
    schedule += [f"--config.checkpoint_every={steps}", f"--config.log_every={max(1, steps // 20)}"]
    run.stage("train", [python, "train.py", *train, *schedule, "--workdir", str(work / "run")], env)
    shutil.copyfile(work / "run" / "metrics.jsonl", out / "metrics.jsonl")
    run.save(stage="export", **training_figures(work / "run", bench))
    for old in out.glob("model.part-*.npz"):
        old.unlink()
    run.stage(
        "export",
        [python, "-m", "dgcmjax.commands.export_model", "--workdir", str(work / "run")]
        + ["--out", str(work / "model.npz"), "--kernels", "float16"]
        + ["--max-part-mb", str(MAX_FILE_MB)],
        env,
    )
    parts = sorted(work.glob("model.part-*.npz"))
    for part in parts:
        shutil.move(part, out / part.name)
    run.save(stage="done", model_parts=[p.name for p in parts])
    run.close()
    print(json.dumps(run.summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
