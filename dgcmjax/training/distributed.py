"""Runs over several processes (hosts) on JAX's multi-controller runtime.

Every process runs the same program; ``jax.distributed.initialize`` connects them through a
coordinator (process 0's address), after which ``jax.devices()`` lists every process's devices
and one jitted step spans them all. Started from explicit flags (``--coordinator HOST:PORT
--num-processes N --process-id K``), or, without them, from the environment a cluster scheduler
that JAX detects sets (Slurm's ``srun`` with more than one task); otherwise a run is one process.
On CPU the processes' collectives go through gloo.

What listens where: process 0 runs the coordination service on the ``--coordinator`` address
(or ``--bind``), nowhere else; gloo's collectives connect every pair of processes on ports the
kernel picks, on the address each host resolves itself to. The service has no authentication:
anyone who can reach the port can join the run, so the network between the hosts must be
trusted. Failures are bounded: processes that do not all join within ``init_timeout_s`` end,
and a process that stops sending heartbeats for ``peer_timeout_s`` ends every other one
(:mod:`dgcmjax.training.supervisor` turns the runtime's fatal end into one line). At the start
every process checks that all were started with the same process count, config and code.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import socket
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import jax
    import numpy as np

DEFAULT_INIT_TIMEOUT_S = 120  # for every process to join (a loaded machine starts slowly)
DEFAULT_PEER_TIMEOUT_S = 60  # without a heartbeat before a process counts as dead
BARRIER_TIMEOUT_S = 7 * 24 * 3600  # a barrier waits for work (data generation), not for peers
CODE_PACKAGES = ("configs", "dgcmjax", "render")  # whose sources make the code's fingerprint
_KEY = "dgcmjax"  # prefix of this program's keys in the coordination service's store


class DistributedError(ValueError):
    """Flags or an environment that cannot start a multi-process run; the message says why."""


class PeerMismatch(DistributedError):
    """Processes started with different process counts, configs or code."""


@dataclass(frozen=True)
class Processes:
    """This run's processes: how many, which one this is, and how they were started."""

    count: int
    index: int
    started_by: str  # "flags", "slurm" or "single"

    @property
    def is_main(self) -> bool:
        """Process 0 alone writes logs, metrics, the progress bar and the dataset."""
        return self.index == 0

    @property
    def label(self) -> str:
        """ "process K of N", the name of this process in messages."""
        return f"process {self.index} of {self.count}"


def slurm_tasks(environ: Mapping[str, str]) -> int:
    """How many tasks the Slurm job step (``srun``) this process belongs to has: 1 outside
    Slurm and in a batch script's own step, where only one process runs whatever the job's
    ``--ntasks`` (joining N processes there would wait for N - 1 that never start)."""
    if "SLURM_JOB_ID" not in environ or "SLURM_PROCID" not in environ:
        return 1
    return int(environ.get("SLURM_STEP_NUM_TASKS") or 1)


def planned(
    coordinator: str | None,
    num_processes: int | None,
    process_id: int | None,
    environ: Mapping[str, str] = os.environ,
    bind: str | None = None,
    init_timeout_s: float = DEFAULT_INIT_TIMEOUT_S,
    peer_timeout_s: float = DEFAULT_PEER_TIMEOUT_S,
) -> Processes:
    """Who this process will be, from the flags or Slurm's environment, checked without JAX
    (so a supervisor can start before JAX is imported).

    Raises:
        DistributedError: flags given in part, a malformed address, an id out of range, a
            timeout below 1 s.
    """
    flags = (coordinator, num_processes, process_id)
    if bind is not None and coordinator is None:
        raise DistributedError("--bind HOST:PORT only goes with --coordinator HOST:PORT")
    for name, value in (("--init-timeout", init_timeout_s), ("--peer-timeout", peer_timeout_s)):
        if not value >= 1:
            raise DistributedError(f"{name} must be at least 1 second, got {value}")
    if any(f is not None for f in flags):
        if any(f is None for f in flags):
            raise DistributedError(
                "a multi-process run needs all of --coordinator HOST:PORT, --num-processes N "
                "and --process-id K (the same coordinator and N in every process)"
            )
        _host_port(str(coordinator), "--coordinator")
        if bind is not None:
            _host_port(bind, "--bind")
        if num_processes < 1 or not 0 <= process_id < num_processes:
            raise DistributedError(
                f"--process-id {process_id} must be in 0..{num_processes - 1} "
                f"(--num-processes {num_processes})"
            )
        if num_processes == 1:
            return Processes(1, 0, "single")
        return Processes(num_processes, process_id, "flags")
    tasks = slurm_tasks(environ)
    if tasks > 1:
        return Processes(tasks, int(environ["SLURM_PROCID"]), "slurm")
    return Processes(1, 0, "single")


def _host_port(address: str, flag: str) -> tuple[str, int]:
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise DistributedError(f"{flag} {address!r} is not HOST:PORT (a port in 1..65535)")
    return host.strip("[]"), int(port)


def check_port_free(address: str, flag: str) -> None:
    """DistributedError unless ``address`` (HOST:PORT) can be listened on here: a port in use
    (another run's coordinator, say) is refused before the runtime tries it, which used to
    crash process 0 while the others waited out the join timeout."""
    host, port = _host_port(address, flag)
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as error:
        raise DistributedError(f"{flag} {address}: {host!r} does not resolve ({error})") from None
    family, kind, proto, _, sockaddr = infos[0]
    with socket.socket(family, kind, proto) as probe:
        # As a server binds: a port a closed run left in TIME_WAIT is free, a listener is not.
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(sockaddr)
        except OSError as error:
            if error.errno == errno.EADDRINUSE:
                raise DistributedError(
                    f"{flag} {address}: port {port} is already in use on this machine (another "
                    "run's coordinator?): give every process another free port"
                ) from None
            raise DistributedError(
                f"{flag} {address}: process 0 cannot listen there ({error.strerror}): give an "
                "address of this machine (--bind HOST:PORT to listen on another one)"
            ) from None


def initialize(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    environ: Mapping[str, str] = os.environ,
    *,
    bind: str | None = None,
    init_timeout_s: float = DEFAULT_INIT_TIMEOUT_S,
    peer_timeout_s: float = DEFAULT_PEER_TIMEOUT_S,
    identity: Mapping[str, str] | None = None,
) -> Processes:
    """Join the run's processes (before any other JAX call); returns who this process is.

    Process 0 serves the coordination service on ``bind`` (default: the ``coordinator``
    address itself, never every interface). Every process then publishes its process count,
    ``identity`` (e.g. the config's fingerprint) and :func:`code_fingerprint`, and refuses to
    run beside a process whose differ. Last, one collective over every device sets up gloo's
    connections while the processes are in step (set up later, by the first training step, a
    process compiling 30 s slower than another made gloo's rendezvous time out).

    Raises:
        DistributedError: bad flags, a port in use; PeerMismatch: processes that differ.
    """
    processes = planned(
        coordinator, num_processes, process_id, environ, bind, init_timeout_s, peer_timeout_s
    )
    if processes.count == 1:
        return processes
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU devices of processes
    timeouts = {
        "initialization_timeout": int(init_timeout_s),
        "heartbeat_timeout_seconds": int(peer_timeout_s),
        "shutdown_timeout_seconds": int(peer_timeout_s),
    }
    if processes.started_by == "flags":
        bind = bind or str(coordinator)
        if processes.is_main:
            check_port_free(bind, "--bind" if bind != coordinator else "--coordinator")
        jax.distributed.initialize(
            coordinator, num_processes, process_id, coordinator_bind_address=bind, **timeouts
        )
    else:
        jax.distributed.initialize(**timeouts)  # JAX reads Slurm's task, node, address variables
    joined = Processes(jax.process_count(), jax.process_index(), processes.started_by)
    check_peers(
        joined, processes.count, {**(identity or {}), "code": code_fingerprint()}, init_timeout_s
    )
    from jax.experimental import multihost_utils

    multihost_utils.sync_global_devices("dgcmjax-start")
    return joined


def _client() -> Any:
    """The coordination service's client of this process (JAX's own)."""
    from jax._src import distributed as jax_distributed

    return jax_distributed.global_state.client


def check_peers(
    processes: Processes, asked: int, identity: Mapping[str, str], timeout_s: float
) -> None:
    """Publish this process's ``asked`` process count and ``identity``, read every other
    process's, and compare each with process 0's: every process then names the same culprit.
    A refusing process calls :func:`leave` once it has said why.

    Raises:
        PeerMismatch: naming the first process and field that differ;
        DistributedError: a process that did not publish within ``timeout_s``.
    """
    client = _client()
    mine = {"processes": asked, **identity}
    client.key_value_set(f"{_KEY}/peer/{processes.index}", json.dumps(mine, sort_keys=True))
    records = {}
    for k in range(processes.count):
        if k == processes.index:
            records[k] = mine
            continue
        try:
            text = client.blocking_key_value_get(f"{_KEY}/peer/{k}", int(timeout_s * 1e3))
        except Exception as error:  # the runtime's own error type
            raise DistributedError(
                f"process {k} joined but did not say how it was started within {timeout_s:g} s "
                f"(--init-timeout): it ended or hangs ({str(error).splitlines()[0]})"
            ) from None
        records[k] = json.loads(text)
    for k in range(1, processes.count):
        problem = _difference(k, records[k], records[0], processes.index)
        if problem is not None:
            raise PeerMismatch(problem)


LEAVE_GRACE_S = 2.0  # process 0 outlives the others' leaving by this much (their own exit)


def leave(processes: Processes, timeout_s: float) -> None:
    """Say this process is leaving after a refusal; process 0 (whose exit ends the
    coordination service, and so the others at once) first waits up to ``timeout_s`` for every
    other process to say so too, then :data:`LEAVE_GRACE_S` for them to end with their own
    status."""
    client = _client()
    if client is None:
        return
    try:
        client.key_value_set(f"{_KEY}/left/{processes.index}", "1")
        if not processes.is_main:
            return
        deadline = time.monotonic() + timeout_s
        for k in range(1, processes.count):
            remaining = max(1, int((deadline - time.monotonic()) * 1e3))
            client.blocking_key_value_get(f"{_KEY}/left/{k}", remaining)
    except Exception:  # the runtime's own error type: a process left without saying so
        return
    time.sleep(LEAVE_GRACE_S)


def _difference(k: int, theirs: Mapping[str, Any], first: Mapping[str, Any], me: int) -> str | None:
    """Why process ``k`` (record ``theirs``) cannot run with process 0 (record ``first``), as
    process ``me`` says it."""
    who = "this process" if k == me else f"process {k}"
    zero = "this one" if me == 0 else "process 0"
    if theirs.get("processes") != first.get("processes"):
        return (
            f"{who} was started with --num-processes {theirs.get('processes')} and {zero} with "
            f"{first.get('processes')}: give every process the same --num-processes"
        )
    for field in sorted(set(theirs) | set(first)):
        if theirs.get(field) != first.get(field):
            what = {"config": "config (file and overrides)", "code": "code (dgcmjax sources)"}
            return (
                f"{who} runs another {what.get(field, field)} than {zero} "
                f"({str(theirs.get(field))[:12]} against {str(first.get(field))[:12]}): start "
                "every process with the same checkout, config and overrides"
            )
    return None


def code_fingerprint(root: Path | None = None) -> str:
    """SHA-256 of this program's Python sources (:data:`CODE_PACKAGES` under the repository):
    equal on two hosts exactly when they run the same code."""
    root = root or Path(__file__).resolve().parents[2]
    digest = hashlib.sha256()
    for package in CODE_PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            digest.update(str(path.relative_to(root)).encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()


def config_fingerprint(config_json: str) -> str:
    """SHA-256 of a config's JSON (``configs.loader.config_to_json``)."""
    return hashlib.sha256(config_json.encode()).hexdigest()


_barriers: dict[str, int] = {}  # how often each barrier was passed (an id serves once)


def barrier(name: str, timeout_s: float = BARRIER_TIMEOUT_S) -> None:
    """Wait until every process reaches the barrier ``name`` (a no-op for one process).

    A barrier of the coordination service, not a collective: gloo would give up on a process
    that arrives 30 s after the others (process 0 generating the dataset, say); a process that
    dies meanwhile is found by its missing heartbeats instead.
    """
    import jax

    if jax.process_count() > 1:
        _barriers[name] = _barriers.get(name, 0) + 1
        _client().wait_at_barrier(f"{_KEY}/{name}/{_barriers[name]}", int(timeout_s * 1e3))


def local_value(x: jax.Array) -> np.ndarray:
    """The value of a replicated (possibly multi-process) array, from this process's copy."""
    import numpy as np

    return np.asarray(x.addressable_data(0))


def local_rows(rows: int, processes: Processes) -> range:
    """This process's rows of a batch axis of ``rows`` split evenly over every device: its
    devices are one contiguous block of the mesh (:func:`dgcmjax.training.train_step.device_mesh`
    orders devices by process), so its rows are one contiguous block too."""
    per_process = rows // processes.count
    return range(processes.index * per_process, (processes.index + 1) * per_process)
