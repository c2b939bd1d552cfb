"""Several processes against one: the same global batch on 1 process x N devices and on N
processes x 1 device (loopback, CPU collectives through gloo), timed, and the collectives of the
compiled step counted.

:func:`compare` starts both runs as subprocesses of :func:`worker` (``python -m
dgcmjax.training.throughput_processes``) and returns ``processes_N_over_1`` (pairs/s of the
N-process run over the 1-process run) with each run's figures. A third run bounds what any
collective could cost: N independent single-device processes, each with 1/N of the batch,
started together and timed over the same window, with no communication at all
(``independent_N_over_1``, their summed pairs/s over the 1-process run's).
"""

from __future__ import annotations

import collections
import json
import os
import re
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from configs.loader import load_config

REPO = Path(__file__).resolve().parents[2]
COLLECTIVE = re.compile(
    r"[ =](all-reduce|collective-permute|all-to-all|all-gather|reduce-scatter)(?:-start)?\("
)
RESULT = "THROUGHPUT "


def collectives(hlo_text: str) -> dict[str, int]:
    """Counts of each collective op in a compiled module's text (async starts counted once)."""
    return dict(collections.Counter(COLLECTIVE.findall(hlo_text)))


def worker(argv: list[str]) -> None:
    """One process of a run: ``CONFIG DATA STEPS N K PORT [OVERRIDE ...]``; process 0 prints
    the run's figures after :data:`RESULT`."""
    config_path, data, steps, n, k, port, *overrides = argv
    steps, n, k = int(steps), int(n), int(k)
    from dgcmjax.training import distributed

    processes = distributed.initialize(f"127.0.0.1:{port}", n, k) if n > 1 else None
    import jax

    from dgcmjax.training import device_pipeline, train_step
    from dgcmjax.training.loop import SINGLE_PROCESS, host_sampler, split_objects
    from render.dataset import open_dataset

    processes = processes or SINGLE_PROCESS
    config = load_config(config_path, [f"--config.data.dir={data}", *overrides])
    ds = open_dataset(data)
    objects, _ = split_objects(ds, config.holdout_per_class)
    mesh = train_step.device_mesh()
    pipeline, plan = device_pipeline.choose(config, ds, objects, mesh.devices.size)
    graphdef, _, state, optimizer = train_step.build(config)
    state = jax.device_put(state, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))
    if pipeline == "device":
        views = device_pipeline.put_views(config, ds, plan, 0, mesh)
        step = device_pipeline.make_device_step(
            graphdef, optimizer, mesh, views, config.seed, train_step.batch_norm_stats(config)
        )
        inputs = [views.arrays] * (steps + 1)
    else:
        sampler, rows = host_sampler(config, ds, objects, processes)
        step = train_step.make_step(
            graphdef, optimizer, mesh, stats=train_step.batch_norm_stats(config)
        )
        inputs = [
            train_step.shard_batch(sampler.batch(s, *rows).arrays(), mesh) for s in range(steps + 1)
        ]
    counts = collectives(step.lower(state, inputs[0]).compile().as_text())
    state, metrics = step(state, inputs[0])
    jax.block_until_ready(metrics)
    if processes.count > 1:
        distributed.barrier("timed")
    else:
        _file_barrier()
    t = time.perf_counter()
    for x in inputs[1:]:
        state, metrics = step(state, x)
    jax.block_until_ready(metrics)
    seconds = (time.perf_counter() - t) / steps
    if processes.is_main:  # every process of an independent run
        pairs = config.batch_positive + config.batch_negative
        report = {
            "processes": processes.count,
            "devices": int(mesh.devices.size),
            "input_pipeline": pipeline,
            "pairs_per_s": pairs / seconds,
            "loss": float(distributed.local_value(metrics["loss"])),
            "collectives": counts,
        }
        print(RESULT + json.dumps(report), flush=True)


def _file_barrier() -> None:
    """Independent processes start their timed steps together: each leaves a file in
    ``$DGCM_BARRIER_DIR`` and waits for ``$DGCM_BARRIER_COUNT`` of them (no-op when unset)."""
    folder, count = os.environ.get("DGCM_BARRIER_DIR"), int(os.environ.get("DGCM_BARRIER_COUNT", 1))
    if not folder:
        return
    Path(folder, str(os.getpid())).touch()
    while len(os.listdir(folder)) < count:
        time.sleep(0.005)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run(
    config: str,
    data: Path,
    steps: int,
    n: int,
    devices_each: int,
    overrides,
    timeout_s: float,
    independent: bool = False,
) -> list[dict]:
    """``n`` processes of ``devices_each`` devices (one run, or ``independent`` single-process
    runs); the reports of the processes that print one (the main one, or each independent one)."""
    env = {
        **os.environ,
        # the caller's own flags kept: the device count is appended (XLA takes the last)
        "XLA_FLAGS": f"{os.environ.get('XLA_FLAGS', '')} "
        f"--xla_force_host_platform_device_count={devices_each}",
        "PYTHONPATH": str(REPO),
    }
    port = str(_free_port())
    command = [sys.executable, "-m", "dgcmjax.training.throughput_processes"]
    joined = "1" if independent else str(n)
    barrier = tempfile.TemporaryDirectory(prefix="dgcm-barrier-") if independent else None
    if barrier is not None:
        env |= {"DGCM_BARRIER_DIR": barrier.name, "DGCM_BARRIER_COUNT": str(n)}
    running = [
        subprocess.Popen(
            [*command, config, str(data), str(steps), joined, "0" if independent else str(k)]
            + [port, *overrides],
            env=env,
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for k in range(n)
    ]
    outputs = []
    try:
        for p in running:
            outputs.append(p.communicate(timeout=timeout_s)[0])
    finally:
        for p in running:
            p.kill()
        if barrier is not None:
            barrier.cleanup()
    failed = [k for k, p in enumerate(running) if p.returncode != 0]
    if failed:
        tail = outputs[failed[0]].strip().splitlines()[-1:] or ["no output"]
        raise RuntimeError(f"process {failed[0]} of {n} failed: {tail[0]}")
    lines = [x for out in outputs for x in out.splitlines() if x.startswith(RESULT)]
    return [json.loads(line[len(RESULT) :]) for line in lines]


def compare(
    config: str, data: Path, steps: int, processes: int, overrides=(), timeout_s: float = 600
) -> dict:
    """1 process x ``processes`` devices, then ``processes`` processes x 1 device, then
    ``processes`` independent processes of 1 device and 1/``processes`` of the batch each."""
    c = load_config(config, list(overrides))
    if c.batch_positive % processes or c.batch_negative % processes:
        raise ValueError(
            f"the batch ({c.batch_positive} + {c.batch_negative}) must divide by {processes}"
        )
    share = [
        f"--config.batch_positive={c.batch_positive // processes}",
        f"--config.batch_negative={c.batch_negative // processes}",
    ]
    (one,) = _run(config, data, steps, 1, processes, overrides, timeout_s)
    (many,) = _run(config, data, steps, processes, 1, overrides, timeout_s)
    alone = _run(config, data, steps, processes, 1, [*overrides, *share], timeout_s, True)
    return {
        f"processes_{processes}_over_1": many["pairs_per_s"] / one["pairs_per_s"],
        f"independent_{processes}_over_1": sum(r["pairs_per_s"] for r in alone)
        / one["pairs_per_s"],
        "collectives": many["collectives"],
        "one_process": one,
        f"{processes}_processes": many,
        f"{processes}_independent_processes": alone,
    }


if __name__ == "__main__":
    worker(sys.argv[1:])
