"""Training over two processes (JAX's multi-controller runtime, CPU collectives through gloo).

Two processes with 2 fake CPU devices each must train as one process with 4: the same global
batch (the device pipeline: each process decodes and holds only its own devices' shares of the
views and builds only its rows) and the same step, so the same losses; a second two-process
invocation resumes from the checkpoint the first wrote; and a resume with another process count
is refused before anything is compiled. (The host pipeline's split of the rows is
``distributed.local_rows``, below; tests/test_multiprocess_failures.py runs it over two
processes.)
"""

import json
import os
import socket
import subprocess
import sys

import pytest
from conftest import REPO

from configs.loader import load_config
from dgcmjax.training.loop import ensure_dataset

SMOKE = REPO / "configs" / "train" / "smoke.py"
TIMEOUT_S = 600
DEVICE = ("--config.input_pipeline=device",)  # pairs made inside the jitted step


@pytest.fixture(scope="module")
def smoke_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("multihost-data") / "data"
    ensure_dataset(load_config(SMOKE, [f"--config.data.dir={root}"]), root.parent)
    return root


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def train_command(workdir, data, steps: int, extra: tuple[str, ...] = ()) -> list[str]:
    return [
        sys.executable,
        str(REPO / "train.py"),
        "--config",
        str(SMOKE),
        "--workdir",
        str(workdir),
        f"--config.data.dir={data}",
        f"--config.steps={steps}",
        "--config.log_every=2",
        "--config.checkpoint_every=2",
        "--config.eval_every=1000",
        "--config.holdout_per_class=0",  # no held-out evaluation: its compilation is not tested here
        *extra,
    ]


def environment(devices: int) -> dict[str, str]:
    return {
        **os.environ,
        "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={devices}",
        "DGCMJAX_ALLOCATOR": "system",
        "PYTHONPATH": str(REPO),
    }


def run_processes(
    workdir, data, steps: int, processes: int, devices_each: int, extra: tuple[str, ...] = ()
) -> list[str]:
    """Run ``train.py`` as ``processes`` processes (``extra`` flags); returns their outputs."""
    command = train_command(workdir, data, steps, extra)
    port = free_port()
    running = [
        subprocess.Popen(
            command
            + (
                ["--coordinator", f"127.0.0.1:{port}", "--num-processes", str(processes)]
                + ["--process-id", str(k)]
                if processes > 1
                else []
            ),
            env=environment(devices_each),
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for k in range(processes)
    ]
    outputs = []
    try:
        for p in running:
            out, _ = p.communicate(timeout=TIMEOUT_S)
            outputs.append(out)
            assert p.returncode == 0, out[-4000:]
    finally:
        for p in running:
            p.kill()
    return outputs


def losses(workdir) -> dict[int, float]:
    rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    return {r["step"]: r["train/loss"] for r in rows if "train/loss" in r}


@pytest.mark.slow  # about two minutes: four train.py invocations (three compile)
def test_two_processes_train_as_one_and_resume(smoke_data, tmp_path):
    single = tmp_path / "one-process"
    run_processes(single, smoke_data, 6, processes=1, devices_each=4, extra=DEVICE)
    reference = losses(single)
    assert sorted(reference) == [2, 4, 6]

    multi = tmp_path / "two-processes"
    outputs = run_processes(multi, smoke_data, 4, processes=2, devices_each=2, extra=DEVICE)
    assert "4 device(s)" in outputs[0] and "2 processes" in outputs[0]
    assert "DGCM-Net" not in outputs[1]  # process 1 prints no summaries
    assert "pairs made on the device" in outputs[0]
    first = losses(multi)
    assert sorted(first) == [2, 4]  # written by process 0 alone, once per step
    outputs = run_processes(multi, smoke_data, 6, processes=2, devices_each=2, extra=DEVICE)
    assert "resumed" in outputs[0] and "at step 4" in outputs[0]
    resumed = losses(multi)
    for step in (2, 4, 6):
        assert resumed[step] == pytest.approx(reference[step], rel=1e-4), step

    refused = subprocess.run(
        train_command(multi, smoke_data, 8, DEVICE),
        env=environment(4),
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
    )
    assert refused.returncode == 2
    assert "2 processes" in refused.stderr and "Traceback" not in refused.stderr


def test_processes_start_from_flags_or_slurm_and_bad_flags_are_refused():
    from dgcmjax.training import distributed

    assert distributed.slurm_tasks({}) == 1
    batch_step = {"SLURM_JOB_ID": "7", "SLURM_NTASKS": "4"}  # sbatch's own step: one process
    assert distributed.slurm_tasks(batch_step) == 1
    srun = {**batch_step, "SLURM_PROCID": "2", "SLURM_STEP_NUM_TASKS": "4"}
    assert distributed.slurm_tasks(srun) == 4
    single = distributed.initialize(environ={})
    assert (single.count, single.index, single.is_main) == (1, 0, True)
    for flags, message in (
        (("127.0.0.1:1", 2, None), "needs all of"),
        (("localhost", 2, 0), "not HOST:PORT"),
        (("127.0.0.1:1", 2, 2), "must be in 0..1"),
    ):
        with pytest.raises(distributed.DistributedError, match=message):
            distributed.initialize(*flags, environ={})
    rows = [distributed.local_rows(8, distributed.Processes(2, k, "flags")) for k in (0, 1)]
    assert rows == [range(0, 4), range(4, 8)]


def test_the_slurm_script_runs_train_py_once_a_node_through_srun(tmp_path):
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    fake_srun = bin_dir / "srun"
    fake_srun.write_text('#!/usr/bin/env bash\nprintf "%s\\n" "$@" > "$SRUN_ARGS"\n')
    fake_srun.chmod(0o755)
    env = {
        **os.environ,
        "PATH": f"{bin_dir}:{os.environ['PATH']}",
        "SRUN_ARGS": str(tmp_path / "args"),
        "DGCM_WORKDIR": str(tmp_path / "run"),
        "DGCM_REPO": str(REPO),
    }
    script = REPO / "scripts" / "slurm_train.sbatch"
    done = subprocess.run(["bash", str(script), "--config.steps=9"], env=env, capture_output=True)
    assert done.returncode == 0, done.stderr
    args = (tmp_path / "args").read_text().splitlines()
    assert args[:2] == ["--ntasks-per-node=1", "--kill-on-bad-exit=1"]
    assert args[3:] == [
        "train.py",
        "--config",
        "configs/train/paper.py",
        "--workdir",
        str(tmp_path / "run"),
        "--config.steps=9",
    ]
    del env["DGCM_WORKDIR"]
    refused = subprocess.run(["bash", str(script)], env=env, capture_output=True, text=True)
    assert refused.returncode == 2 and "DGCM_WORKDIR" in refused.stderr
