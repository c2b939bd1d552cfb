"""Pair batches: any subset of a batch's rows alone equals those rows of the whole batch, and
worker processes make the same batches, in step order, as the background thread."""

import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest

from dgcmjax.training import loader
from dgcmjax.training.batches import PairBatch, PairSampler
from dgcmjax.training.loader import batches
from render.dataset import open_dataset


@pytest.fixture(scope="module")
def sampler(tiny_dataset) -> PairSampler:
    ds = open_dataset(tiny_dataset)
    return PairSampler(ds, range(len(ds.object_ids)), 4, 3, seed=5)


def assert_same(a: PairBatch, b: PairBatch) -> None:
    for field in dataclasses.fields(PairBatch):
        np.testing.assert_array_equal(getattr(a, field.name), getattr(b, field.name), field.name)


def test_a_share_of_the_rows_equals_those_rows_of_the_whole_batch(sampler):
    whole = sampler.batch(7)
    part = sampler.batch(7, range(1, 3), range(2, 3))
    assert part.normals_i.shape[0] == 2 and part.negative_i.shape[0] == 1
    np.testing.assert_array_equal(part.normals_i, whole.normals_i[1:3])
    np.testing.assert_array_equal(part.target, whole.target[1:3])
    np.testing.assert_array_equal(part.mask_i, whole.mask_i[1:3])
    np.testing.assert_array_equal(part.negative_e, whole.negative_e[2:3])
    np.testing.assert_array_equal(part.sources, whole.sources[[1, 2, 4 + 2]])
    assert not np.array_equal(whole.normals_i, sampler.batch(8).normals_i)


def test_rows_outside_the_batch_are_refused(sampler):
    with pytest.raises(ValueError, match="positive rows"):
        sampler.batch(0, range(3, 6))
    with pytest.raises(ValueError, match="negative rows"):
        sampler.batch(0, None, range(0, 4, 2))


@pytest.mark.parametrize("handover", ["shared memory", "pickled"])
def test_worker_processes_make_the_threads_batches_in_step_order(sampler, handover, monkeypatch):
    """Both hand-overs: blocks in /dev/shm, and pickled results where /dev/shm is too small."""
    if handover == "pickled":
        monkeypatch.setattr(loader, "_shared_blocks", lambda count, nbytes: None)

    def first(n, **kw):
        out = []
        for step, batch in batches(sampler, 3, **kw):
            out.append((step, batch))
            if len(out) == n:
                return out

    threaded = first(4, workers=0)
    shared_before = set(os.listdir("/dev/shm"))
    pooled = first(4, workers=2, positive_rows=None, negative_rows=None)
    assert set(os.listdir("/dev/shm")) <= shared_before, "the loader left blocks in /dev/shm"
    assert [s for s, _ in threaded] == [s for s, _ in pooled] == [3, 4, 5, 6]
    for (_, a), (_, b) in zip(threaded, pooled, strict=True):
        assert_same(a, b)
    with pytest.raises(ValueError, match="loader workers"):
        next(batches(sampler, 0, workers=-1))


def _children(pid: int) -> list[int]:
    """The live processes whose parent is ``pid`` (from /proc)."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()
        if int(fields[1]) == pid and fields[0] != "Z":
            found.append(int(entry))
    return found


def _workers() -> list[int]:
    """This process's loader workers: the children of its fork server's process."""
    servers = [
        p
        for p in _children(os.getpid())
        if b"forkserver" in Path(f"/proc/{p}/cmdline").read_bytes()
    ]
    return [w for server in servers for w in _children(server)]


@pytest.mark.parametrize("handover", ["shared memory", "pickled"])
def test_a_killed_worker_is_replaced_and_its_batches_made_again(
    sampler, handover, monkeypatch, capfd
):
    """A worker killed by SIGKILL (the OOM killer, say) ended training in a
    ``BrokenProcessPool`` traceback. New workers take over and make the batches in flight
    again: every batch is still the sampler's batch of its step, in step order, and stderr says
    in one line which worker died and how."""
    import signal

    if handover == "pickled":
        monkeypatch.setattr(loader, "_shared_blocks", lambda count, nbytes: None)
    stream = batches(sampler, 10, workers=2)
    got = [next(stream)]
    workers = _workers()
    assert len(workers) == 2, workers
    os.kill(workers[0], signal.SIGKILL)
    got += [next(stream) for _ in range(6)]
    replaced = _workers()
    stream.close()
    assert [s for s, _ in got] == list(range(10, 17))
    for step, batch in got:
        assert_same(batch, sampler.batch(step))
    assert len(replaced) == 2 and workers[0] not in replaced
    err = capfd.readouterr().err
    assert f"loader: loader worker {workers[0]} was killed by SIGKILL; 2 new workers" in err
    assert err.count("loader:") == 1 and "Traceback" not in err


def test_workers_that_keep_dying_end_the_loader_with_one_message(sampler, monkeypatch):
    """Past ``WORKER_RESTARTS`` replacements the loader gives up with a LoaderError saying
    what died and what to do (the training command prints it in one line, exit 1)."""
    import signal

    monkeypatch.setattr(loader, "WORKER_RESTARTS", 0)
    stream = batches(sampler, 0, workers=2)
    next(stream)
    victim = _workers()[0]
    os.kill(victim, signal.SIGKILL)
    with pytest.raises(loader.LoaderError) as error:
        for _ in range(8):
            next(stream)
    message = str(error.value)
    assert f"loader worker {victim} was killed by SIGKILL" in message
    assert "lower --config.loader_workers" in message and "\n" not in message
    assert _workers() == []  # the broken pool's workers are gone


def test_a_worker_ends_when_the_process_it_serves_ends():
    """die_with(owner): a process ends (status PARENT_GONE_EXIT) within 5 s of ``owner``'s
    SIGKILL, though it would sleep for a minute, and though its own parent (here this test, for
    a loader worker the fork server) lives on."""
    import signal
    import subprocess
    import sys
    import time

    owner = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    code = (
        "import sys, time\n"
        "from render.lifetime import die_with\n"
        "die_with(int(sys.argv[1]))\n"
        "print('watching', flush=True)\n"
        "time.sleep(60)\n"
    )
    child = subprocess.Popen(
        [sys.executable, "-c", code, str(owner.pid)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert child.stdout.readline().strip() == "watching"
        os.kill(owner.pid, signal.SIGKILL)
        owner.wait()
        started = time.monotonic()
        assert child.wait(timeout=5) == loader.PARENT_GONE_EXIT
        assert time.monotonic() - started < 5
    finally:
        for process in (owner, child):
            if process.poll() is None:
                process.kill()
                process.wait()
