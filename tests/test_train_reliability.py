"""The training command under failure: a tampered dataset, a killed trainer, a killed loader
worker (issue 30, items 2, 3, 7 and 11). Each run is ``python train.py`` in a subprocess on the
smoke network and a 40-sample 64 px dataset, so what is checked is what a user sees: the exit
code, stderr, and the processes and shared memory left behind."""

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
from conftest import REPO

from configs.loader import load_config

SMOKE_TRAIN = REPO / "configs" / "train" / "smoke.py"
SMOKE_DATA = REPO / "configs" / "data" / "smoke.py"
# The smoke training config's data (64 px crops) shrunk to 4 objects x 2 poses x 5 scales.
TINY64 = ["--config.crop_size=64", "--config.instances_per_class=1"]
TINY64 += ["--config.poses_per_object=2", "--config.samples_per_shard=10"]
RUN_TIMEOUT_S = 300  # one short training subprocess on a loaded 2-core machine


@pytest.fixture(scope="module")
def tiny64(tmp_path_factory) -> Path:
    """A generated 40-sample dataset the smoke network trains on (copy it to modify it)."""
    from render.generate import generate

    root = tmp_path_factory.mktemp("tiny64") / "data"
    generate(load_config(SMOKE_DATA, TINY64), root, workers=1, show_progress=False)
    return root


def train_command(workdir: Path, data: Path, *overrides: str) -> list[str]:
    return [
        sys.executable,
        str(REPO / "train.py"),
        "--config",
        str(SMOKE_TRAIN),
        "--workdir",
        str(workdir),
        f"--config.data.dir={data}",
        "--config.input_pipeline=host",  # the loader under test makes the batches
        *overrides,
    ]


def error_lines(stderr: str) -> list[str]:
    """stderr's lines without the progress bar's (tqdm writes its bar to stderr)."""
    return [line for line in stderr.splitlines() if line.strip() and not line.startswith("train:")]


# -------------------------------------------------------------------------- tampered datasets


def _truncate_shard(root: Path) -> str:
    path = root / "shards" / "00001.zip"
    os.truncate(path, path.stat().st_size // 2)
    return "shards/00001.zip is corrupt or truncated"


def _edit_poses(root: Path) -> str:
    manifest = json.loads((root / "manifest.json").read_text())
    manifest["config"]["poses_per_object"] = 3
    (root / "manifest.json").write_text(json.dumps(manifest))
    return "field 'num_samples' must be objects x poses x scales = 4 x 3 x 5 = 60, got 40"


def _double_fx(root: Path) -> str:
    manifest = json.loads((root / "manifest.json").read_text())
    manifest["intrinsics"]["fx"] *= 2  # (an unknown key: test_dataset.py's manifest edits)
    (root / "manifest.json").write_text(json.dumps(manifest))
    return "field 'intrinsics' must equal config.camera"


def _short_samples(root: Path) -> str:
    """Every sample 40 bytes short, in shards with valid CRCs: found only when a sample is read,
    in the loader (worker processes or its thread)."""
    for path in sorted((root / "shards").glob("*.zip")):
        with zipfile.ZipFile(path) as zf:
            members = {n: zf.read(n) for n in zf.namelist()}
        for name in members:
            if name.startswith("samples/"):
                members[name] = members[name][:-40]
        with zipfile.ZipFile(path, "w") as zf:
            for name, data in members.items():
                zf.writestr(name, data)
    return "is unreadable (ValueError: the sample holds"


@pytest.mark.parametrize(
    ("tamper", "workers"),
    [
        (_truncate_shard, 0),
        (_edit_poses, 0),
        (_double_fx, 0),
        (_short_samples, 0),
        (_short_samples, 2),
    ],
    ids=["truncated-shard", "manifest-poses", "manifest-fx", "short-samples", "short-in-workers"],
)
def test_a_tampered_dataset_ends_training_in_one_line(tmp_path, tiny64, tamper, workers):
    """Issue 30, items 7 and 11: a truncated shard or an edited manifest ended training in
    tracebacks (a ShardError, a DatasetError) with exit 1; a manifest whose intrinsics disagree
    with its config (fx doubled, an unknown key) was trained on. Each is now one line ``error:
    ...`` naming the file and the fix, exit 2, whether the loader reads in its thread or in
    worker processes."""
    data = tmp_path / "data"
    shutil.copytree(tiny64, data)
    message = tamper(data)
    command = train_command(tmp_path / "run", data, "--config.steps=2")
    result = subprocess.run(
        [*command, f"--config.loader_workers={workers}"],
        capture_output=True,
        text=True,
        timeout=RUN_TIMEOUT_S,
        cwd=REPO,
    )
    lines = error_lines(result.stderr)
    assert result.returncode == 2, result.stderr[-3000:]
    assert "Traceback" not in result.stderr, result.stderr[-3000:]
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    assert message in lines[0] and str(data) in lines[0], lines[0]
    assert "regenerate" in lines[0] or "render.generate" in lines[0]
