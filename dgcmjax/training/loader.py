"""Pair batches made ahead of the training step: in a background thread, or in worker processes.

Batch k is a pure function of (seed, k) (:class:`~dgcmjax.training.batches.PairSampler`), so
workers build whole batches in any order and the consumer takes them in step order: the
batches, and so a run's trajectory, do not depend on how many workers made them. Worker
processes start from a fork server (no JAX in them: they import numpy and ``render`` only) and
open the dataset themselves.

Failures. A worker dies with the process that made the pool: a thread in it waits on that
process (a pidfd) and ends the worker the moment it is gone, so a SIGKILLed trainer leaves no
worker behind, and with the workers gone the fork server and multiprocessing's resource tracker
end too (each lives while a worker holds its pipe) and the tracker unlinks the batches' shared
memory and the queues' semaphores. A worker that dies on its own (the OOM killer, a kill) is
replaced: the pool is started again and the batches in flight are made again, the same bytes
since a batch is a function of its step; after :data:`WORKER_RESTARTS` replacements a run ends
with a :class:`LoaderError`.
"""

from __future__ import annotations

import collections
import concurrent.futures
import multiprocessing as mp
import os
import queue
import signal
import sys
import threading
import time
import warnings
from collections.abc import Iterator
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import shared_memory

import numpy as np

from dgcmjax.training.batches import PairBatch, PairSampler, SamplerSpec
from render.lifetime import PARENT_GONE_EXIT, die_with  # noqa: F401 (re-exported)

Layout = list[tuple[str, tuple, np.dtype]]
_ALIGN = 64  # bytes: every array of a block starts on a cache line

WORKER_RESTARTS = 3  # worker pools started again after a worker died, before a run gives up

_worker_sampler: PairSampler | None = None  # the sampler of this worker process


class LoaderError(RuntimeError):
    """The loader cannot make batches (its workers keep dying); the message says what to do."""


def _start_worker(spec: SamplerSpec, owner: int) -> None:
    """A worker's initializer: die with ``owner`` (the pool's process) and build the sampler."""
    global _worker_sampler
    die_with(owner)
    _worker_sampler = spec.build()


def _worker_batch(step: int, positive_rows: range | None, negative_rows: range | None) -> PairBatch:
    assert _worker_sampler is not None, "worker used before its initializer ran"
    return _worker_sampler.batch(step, positive_rows, negative_rows)


def _aligned_bytes(shape: tuple, dtype: np.dtype) -> int:
    """Bytes an array of ``shape`` and ``dtype`` takes in a block, rounded up to ``_ALIGN``."""
    return -(-int(np.prod(shape)) * dtype.itemsize // _ALIGN) * _ALIGN


def _block_bytes(layout: Layout) -> int:
    """Bytes of a block holding ``layout``'s arrays end to end."""
    return max(1, sum(_aligned_bytes(shape, dtype) for _, shape, dtype in layout))


def _views(buffer: memoryview, layout: Layout) -> dict[str, np.ndarray]:
    """``layout``'s arrays over ``buffer`` (no copy; drop them before the block is closed)."""
    views, offset = {}, 0
    for name, shape, dtype in layout:
        views[name] = np.frombuffer(buffer, dtype, int(np.prod(shape)), offset).reshape(shape)
        offset += _aligned_bytes(shape, dtype)
    return views


def _worker_batch_into(
    step: int, positive_rows: range, negative_rows: range, layout: Layout, block_name: str
) -> None:
    """Build batch ``step`` and write it into the shared-memory block ``block_name``."""
    batch = _worker_batch(step, positive_rows, negative_rows)
    block = shared_memory.SharedMemory(block_name)
    try:
        _write_block(block.buf, layout, batch)
    finally:
        block.close()


def _write_block(buffer: memoryview, layout: Layout, batch: PairBatch) -> None:
    """Copy ``batch`` into ``buffer`` (its views end with this call, so the block can close)."""
    for name, view in _views(buffer, layout).items():
        view[...] = getattr(batch, name)


def _read_block(block: shared_memory.SharedMemory, layout: Layout) -> PairBatch:
    """A copy of the batch in ``block``, so the block can take the next one."""
    return PairBatch(**{name: view.copy() for name, view in _views(block.buf, layout).items()})


def _shared_blocks(count: int, nbytes: int) -> list[shared_memory.SharedMemory] | None:
    """``count`` new blocks of ``nbytes``, or None where /dev/shm has not room for twice that
    (a tmpfs short of room kills the writer with SIGBUS on first touch, not with an error)."""
    try:
        stat = os.statvfs("/dev/shm")
    except OSError:
        return None
    if stat.f_bavail * stat.f_frsize < 2 * count * nbytes:
        warnings.warn(
            f"/dev/shm has less than {2 * count * nbytes / 1e6:.0f} MB free: loader workers pickle "
            "their batches instead (slower; give the container a larger --shm-size)",
            stacklevel=3,
        )
        return None
    return [shared_memory.SharedMemory(create=True, size=nbytes) for _ in range(count)]


def batches(
    sampler: PairSampler,
    start: int,
    workers: int = 0,
    positive_rows: range | None = None,
    negative_rows: range | None = None,
    depth: int | None = None,
) -> Iterator[tuple[int, PairBatch]]:
    """Yield ``(step, batch)`` for steps ``start, start + 1, ...``, made ahead of the consumer.

    ``workers`` 0 makes them in one background thread (numpy releases the GIL for much of the
    work); ``workers`` W >= 1 in W processes. ``positive_rows`` / ``negative_rows``: only those
    rows of each batch (a process's share on a cluster). ``depth``: batches made ahead (default 2
    for the thread, 2 W for processes).
    """
    if workers < 0:
        raise ValueError(f"loader workers must be 0 (a thread) or more (processes), not {workers}")
    if workers == 0:
        yield from _thread_batches(sampler, start, positive_rows, negative_rows, depth or 2)
        return
    positive_rows = range(sampler.positives) if positive_rows is None else positive_rows
    negative_rows = range(sampler.negatives) if negative_rows is None else negative_rows
    depth = depth or 2 * workers
    layout = PairBatch.layout(len(positive_rows), len(negative_rows), sampler.ds.size)
    context = mp.get_context("forkserver")
    context.set_forkserver_preload(["dgcmjax.training.batches"])
    spec = sampler.spec()

    def new_pool() -> concurrent.futures.ProcessPoolExecutor:
        return concurrent.futures.ProcessPoolExecutor(
            max_workers=workers,
            mp_context=context,
            initializer=_start_worker,
            initargs=(spec, os.getpid()),
        )

    def submit(step: int, block: shared_memory.SharedMemory | None) -> concurrent.futures.Future:
        if block is None:
            return pool.submit(_worker_batch, step, positive_rows, negative_rows)
        return pool.submit(
            _worker_batch_into, step, positive_rows, negative_rows, layout, block.name
        )

    pool = new_pool()
    blocks = _shared_blocks(depth, _block_bytes(layout))
    free = collections.deque(blocks or [None] * depth)
    pending: collections.deque = collections.deque()
    step, restarts = start, 0
    try:
        while True:
            try:
                while free:
                    future = submit(step, free[0])
                    pending.append((step, free.popleft(), future))
                    step += 1
                done_step, block, future = pending[0]
                result = future.result()  # raises what the worker raised
            except BrokenProcessPool:  # a worker died: the same batches from new workers
                deaths = _worker_deaths(pool)
                restarts += 1
                if restarts > WORKER_RESTARTS:
                    raise LoaderError(
                        f"loader worker processes died {restarts} times ({deaths}): the machine "
                        "may be short of memory; lower --config.loader_workers (0 makes batches "
                        "in a thread) and run the same command again to resume"
                    ) from None
                print(
                    f"loader: {deaths}; {workers} new workers make batches "
                    f"{pending[0][0]}-{pending[-1][0]} again (replacement {restarts} of "
                    f"{WORKER_RESTARTS})",
                    file=sys.stderr,
                    flush=True,
                )
                pool.shutdown(wait=True, cancel_futures=True)
                pool = new_pool()
                pending = collections.deque((k, b, submit(k, b)) for k, b, _ in pending)
                continue
            pending.popleft()
            batch = result if block is None else _read_block(block, layout)
            free.append(block)
            yield done_step, batch
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        for block in blocks or []:
            block.close()
            block.unlink()


def _worker_deaths(pool: concurrent.futures.ProcessPoolExecutor) -> str:
    """What ended a broken pool's workers, e.g. "loader worker 4242 was killed by SIGKILL" (the
    pool's own process table; the others were then ended by the pool itself)."""
    processes = getattr(pool, "_processes", None) or {}
    deadline = time.monotonic() + 5.0
    codes = {}
    for pid, process in list(processes.items()):
        process.join(max(0.0, deadline - time.monotonic()))
        codes[pid] = process.exitcode
    # The pool ends the others with SIGTERM; 255 is a fork server child whose status was lost.
    killed = [(pid, c) for pid, c in codes.items() if c not in (None, -signal.SIGTERM, 255)]
    if not killed:
        return "a loader worker process died"
    parts = []
    for pid, code in killed:
        if code < 0:
            try:
                name = signal.Signals(-code).name
            except ValueError:
                name = f"signal {-code}"
            parts.append(f"loader worker {pid} was killed by {name}")
        else:
            parts.append(f"loader worker {pid} exited with status {code}")
    return ", ".join(parts)


def _thread_batches(
    sampler: PairSampler,
    start: int,
    positive_rows: range | None,
    negative_rows: range | None,
    depth: int,
) -> Iterator[tuple[int, PairBatch]]:
    out: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def work() -> None:
        step = start
        while not stop.is_set():
            try:
                item = (step, sampler.batch(step, positive_rows, negative_rows))
            except BaseException as err:  # surface errors in the consumer
                out.put(err)
                return
            while not stop.is_set():
                try:
                    out.put(item, timeout=0.1)
                    break
                except queue.Full:
                    continue
            step += 1

    thread = threading.Thread(target=work, daemon=True, name="pair-prefetch")
    thread.start()
    try:
        while True:
            item = out.get()
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
