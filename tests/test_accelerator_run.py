"""The accelerator run's smoke mode runs every stage on a CPU: data, bench, a bfloat16 training
run sized from the measured step, export, summary; its model runs on the numpy path."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import REPO

from dgcmjax.network.loading import load_model

# The call's limit: the run's own margin (60 s), generation and the bench (about 70 s alone on
# two cores, most of it compiling; 140 to 240 s beside the suite's other worker) and training's
# start, evaluation and export (about 30 s). RESERVE_S, held back for the last of these, leaves
# the steps nothing (then the run's minimum of 2): the budget's arithmetic runs without minutes
# of training that test nothing more, and a loaded machine still finishes within the limit.
MINUTES = 6.5
RESERVE_S = 300


@pytest.mark.slow  # about two minutes: every stage of the run
def test_the_smoke_run_comes_back_in_at_most_eight_small_files(tmp_path):
    out, work = tmp_path / "out", tmp_path / "work"
    env = {**os.environ, "DGCMJAX_ALLOCATOR": "system"}
    done = subprocess.run(
        ["bash", "scripts/accelerator_run.sh", str(out), "--smoke", "--minutes", str(MINUTES)]
        + ["--workers", "2", "--work", str(work), "--reserve-s", str(RESERVE_S)],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    files = sorted(p for p in out.rglob("*"))
    assert all(p.is_file() and p.parent == out for p in files), files
    assert len(files) <= 8 and all(p.stat().st_size <= 16 * 2**20 for p in files), files
    names = {p.name for p in files}
    assert {"summary.json", "bench.json", "metrics.jsonl", "run.log"} <= names
    summary = json.loads((out / "summary.json").read_text())
    bench = json.loads((out / "bench.json").read_text())
    assert summary["stage"] == "done" and summary["compute_dtype"] == "bfloat16"
    assert summary["elapsed_s"] <= MINUTES * 60 - summary["margin_s"] + 30
    assert summary["pairs_per_s_device_pipeline"] == bench["pairs_per_s_device_pipeline"] > 0
    assert summary["input_headroom"] == bench["input_headroom"] > 0
    assert summary["heldout"]["step"] == summary["training_steps"] >= 2
    assert summary["training_pairs_per_s"] > 0 and summary["training_mfu_vs_matmul"] > 0
    # The parts join into a model file that the numpy path loads (no JAX).
    parts = sorted(out.glob("model.part-*.npz"))
    assert parts and [p.name for p in parts] == summary["model_parts"]
    joined = tmp_path / "model.npz"
    join = subprocess.run(
        [sys.executable, "-m", "dgcmjax.commands.export_model", "--join", *map(str, parts)]
        + ["--out", str(joined)],
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    assert join.returncode == 0, join.stderr
    model = load_model(joined, "numpy")
    S = model.config.crop_size
    descriptor = model.encode(np.zeros((1, S, S, 3), np.float32))
    assert descriptor.dtype == np.float32 and np.isfinite(descriptor).all()
    bad = subprocess.run(
        ["bash", "scripts/accelerator_run.sh", str(out), "--minutes", "0"],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and "--minutes" in bad.stderr
