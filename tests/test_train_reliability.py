"""The training command under failure: a tampered dataset, a killed trainer, a killed loader
worker. Each run is ``python train.py`` in a subprocess on the
smoke network and a 40-sample 64 px dataset, so what is checked is what a user sees: the exit
code, stderr, and the processes and shared memory left behind."""

import contextlib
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
    """A truncated shard or an edited manifest ended training in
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


# -------------------------------------------------------------------------- kills


def session_processes(sid: int) -> dict[int, str]:
    """{pid: command line} of the live (not zombie) processes of session ``sid``: a trainer
    started with ``start_new_session`` and everything it started, reparented or not."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            fields = stat[stat.rindex(")") + 2 :].split()  # after "pid (comm) "
            if int(fields[3]) == sid and fields[0] != "Z":
                found[int(entry.name)] = (entry / "cmdline").read_bytes().replace(b"\0", b" ")
        except (OSError, ValueError):
            continue  # it ended while being read
    return {pid: cmd.decode(errors="replace").strip() for pid, cmd in found.items()}


def kill_session(sid: int) -> None:
    """SIGKILL every process left in session ``sid``, one by one (test clean-up): the resource
    tracker last, after a moment to unlink the run's shared memory once the others are gone."""
    procs = session_processes(sid)
    tracker = [pid for pid, cmd in procs.items() if "resource_tracker" in cmd]
    for pid in procs:
        if pid not in tracker:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, 9)
    _eventually(lambda: not set(tracker) & set(session_processes(sid)), 5.0)
    for pid in session_processes(sid):
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, 9)


def shm_entries() -> set[str]:
    return set(os.listdir("/dev/shm"))


def wait_for(condition, timeout_s: float, what: str, poll_s: float = 0.1):
    """``condition()``'s first truthy value within ``timeout_s``, else a test failure."""
    import time

    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            pytest.fail(f"{what} within {timeout_s} s")
        time.sleep(poll_s)


def logged_steps(workdir: Path) -> int:
    """The last step in ``workdir``'s metrics.jsonl (0 before the first row)."""
    path = workdir / "metrics.jsonl"
    if not path.exists():
        return 0
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.endswith("}")]
    return max((r["step"] for r in rows), default=0)


class Trainer:
    """``train.py`` with loader worker processes in its own session, running until killed."""

    def __init__(self, tmp_path: Path, data: Path, workers: int = 2, steps: int = 1000):
        tmp_path.mkdir(parents=True, exist_ok=True)
        self.workdir = tmp_path / "run"
        self.stderr = tmp_path / "stderr.txt"
        self.shm_before = shm_entries()
        command = train_command(self.workdir, data, f"--config.steps={steps}")
        command += [f"--config.loader_workers={workers}", "--config.log_every=1"]
        command += ["--config.checkpoint_every=100000", "--config.eval_every=100000"]
        with self.stderr.open("w") as err:
            self.process = subprocess.Popen(
                command, cwd=REPO, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True
            )
        self.sid = self.process.pid

    def wait_for_steps(self, steps: int, timeout_s: float = RUN_TIMEOUT_S) -> int:
        def reached() -> int:
            if self.process.poll() is not None:
                pytest.fail(f"the trainer ended with {self.process.returncode}:\n{self.err()}")
            done = logged_steps(self.workdir)
            return done if done >= steps else 0

        return wait_for(reached, timeout_s, f"the trainer logged no step {steps}", 0.2)

    def workers(self) -> list[int]:
        """The loader worker processes: children of the fork server, a child of the trainer."""
        procs = session_processes(self.sid)
        server = [p for p, cmd in procs.items() if "forkserver" in cmd]
        return [p for p in procs if server and _parent(p) == server[0]]

    def loading(self) -> bool:
        """Whether both loader workers run and the batches' shared memory blocks exist."""
        if self.process.poll() is not None:
            pytest.fail(f"the trainer ended with {self.process.returncode}:\n{self.err()}")
        made = shm_entries() - self.shm_before
        return len(self.workers()) == 2 and any(name.startswith("psm_") for name in made)

    def err(self) -> str:
        return self.stderr.read_text()[-3000:]

    def close(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
        self.process.wait(timeout=60)
        kill_session(self.sid)


def _parent(pid: int) -> int:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return -1
    return int(stat[stat.rindex(")") + 2 :].split()[1])


def test_a_killed_trainer_leaves_no_process_and_no_shared_memory(tmp_path, tiny64):
    """After ``kill -9`` of a trainer with two loader workers, the fork
    server, both workers and the resource tracker lived on (parent PID 1) holding 4 ``psm_*``
    blocks and 5 semaphores in /dev/shm. Within 5 s of the kill, nothing the trainer started is
    alive and every /dev/shm entry made during the run is gone."""
    before = shm_entries()
    trainer = Trainer(tmp_path, tiny64)
    try:
        # The loader starts before the step compiles: its workers, and the batches' blocks.
        wait_for(trainer.loading, RUN_TIMEOUT_S, "the trainer started no loader workers")
        trainer.process.kill()
        trainer.process.wait(timeout=60)
        left = lambda: not session_processes(trainer.sid) and not (shm_entries() - before)  # noqa: E731
        if not _eventually(left, 5.0):
            pytest.fail(
                f"5 s after the kill: processes {session_processes(trainer.sid)}, /dev/shm "
                f"entries {sorted(shm_entries() - before)}"
            )
    finally:
        trainer.close()


def _eventually(condition, timeout_s: float) -> bool:
    import time

    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def _losses(workdir: Path) -> dict[int, float]:
    rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    return {r["step"]: r["train/loss"] for r in rows if "train/loss" in r}


@pytest.mark.slow  # two training runs of 24 steps with compilation: about a minute
def test_a_killed_loader_worker_is_replaced_and_the_run_follows_its_trajectory(tmp_path, tiny64):
    """A loader worker SIGKILLed mid-run ended training in a
    ``BrokenProcessPool`` traceback, exit 1. New workers make the batches in flight again: the
    run finishes with exit 0, stderr names the dead worker in one line, and every logged loss is
    the uninterrupted run's (a batch is a function of its step)."""
    steps = 24
    killed = Trainer(tmp_path / "killed", tiny64, steps=steps)
    try:
        killed.wait_for_steps(2)
        victim = killed.workers()[0]
        os.kill(victim, 9)
        assert killed.process.wait(timeout=RUN_TIMEOUT_S) == 0, killed.err()
    finally:
        killed.close()
    err = killed.stderr.read_text()
    assert "Traceback" not in err and err.count("loader: ") == 1, err[-3000:]
    assert f"loader: loader worker {victim} was killed by SIGKILL; 2 new workers" in err
    whole = Trainer(tmp_path / "whole", tiny64, steps=steps)
    try:
        assert whole.process.wait(timeout=RUN_TIMEOUT_S) == 0, whole.err()
    finally:
        whole.close()
    a, b = _losses(killed.workdir), _losses(whole.workdir)
    assert sorted(a) == sorted(b) == list(range(1, steps + 1))
    for step in a:
        assert a[step] == pytest.approx(b[step], rel=1e-5), step
