"""``python quickstart.py --tiny`` end to end: every step writes what the README says, made from
what the step before it wrote (the dataset, its benchmark and contact sheet, a training run,
proposals from experience, a trial with its video)."""

import json
import subprocess
import sys

import numpy as np
import pytest
from conftest import REPO
from PIL import Image, ImageSequence

from dgcmjax.experience.clustering import grasp_error
from dgcmjax.experience.offline import render_views
from render.dataset import open_dataset
from render.objects import make_procedural


@pytest.mark.slow
def test_the_tiny_quickstart_writes_every_result(tmp_path):
    """Each output is checked against its source: the dataset's size against the --tiny
    config, the benchmark's counts against the shard it rendered, the training log's last step
    against the 4 steps asked, each proposal's best grasp against the annotation of the view it
    was proposed for (re-rendered here: the same seed gives the same views), and the video."""
    out = tmp_path / "quickstart"
    done = subprocess.run(
        [sys.executable, str(REPO / "quickstart.py"), "--tiny", "--out", str(out)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert len(open_dataset(out / "data")) == 3 * 2 * 5  # 3 objects x 2 poses x 5 scales
    bench = json.loads((out / "bench.json").read_text())
    assert bench["shards"] == [0] and bench["samples"] == 10 and bench["classes"] == ["can"]
    assert Image.open(out / "preview.png").size[0] == 4 * 128
    rows = [json.loads(line) for line in (out / "train" / "metrics.jsonl").read_text().splitlines()]
    assert max(r["step"] for r in rows) == 4
    last = [key for r in rows if r["step"] == 4 for key in r]
    assert "train/loss" in last and "heldout/retrieval_accuracy" in last  # held-out evaluated
    classes = ("can", "mug")
    views = render_views([make_procedural(c, 5, seed=0) for c in classes], views=2, seed=0)
    errors = []
    for name, (_, query) in zip(classes, views, strict=True):
        result = json.loads((out / f"proposal-{name}.json").read_text())
        assert Image.open(out / f"proposal-{name}.png").format == "PNG"
        errors.append(grasp_error(np.array(result["grasps"][0]["T_cam_grasp"]), query.T_cam_grasp))
    # One experience a class transfers within the offline metric for 132 of 132 queries
    # (docs/results.md): both failing here has a probability under 0.003 (p >= 0.949).
    assert any(dt < 0.05 and dr < 15.0 for dt, dr in errors), errors
    (record,) = [
        json.loads(x) for x in (out / "trials" / "trials-dgcm.jsonl").read_text().splitlines()
    ]
    assert record["trial_id"] == "can-005/0" and record["method"] == "dgcm"
    with Image.open(out / "trial.gif") as gif:
        frames = [np.asarray(f.convert("RGB"), dtype=np.int16) for f in ImageSequence.Iterator(gif)]
    assert len(frames) >= 5 and np.abs(frames[-1] - frames[0]).mean() > 1.0
