"""A multi-process run's processes end in one line, whatever ends them.

JAX's distributed runtime ends a process it judges lost with a C++ fatal error: an abort (exit
134) and a stack dump when another process stops sending heartbeats, when the coordinator goes
away, or when the processes do not all join in time; a Python callback cannot take that over
(this jaxlib cannot pass the runtime's status to one). So :func:`supervise` forks the trainer
before JAX is imported: the child trains with its stderr piped to the parent, which relays it,
keeps the runtime's own log lines and stack dumps out of the terminal,
and when the child ends, ends with its status, after one line ``error: process K of N: ...``
saying why when the child did not say so itself (and naming a file that keeps the runtime's
lines). The child dies with the parent (a kill of the
command leaves no trainer behind): :func:`render.lifetime.die_with`.
"""

from __future__ import annotations

import os
import re
import select
import signal
import socket
import sys
import tempfile
import threading
from dataclasses import dataclass

from render.lifetime import PARENT_GONE_EXIT, die_with

DRAIN_S = 2.0  # seconds the relay waits for the rest of a child's output after it ended
KEPT_BYTES = 4 * 2**20  # of the runtime's lines, for the log a failure names
#: Lines of the runtime, not of the program: absl/glog records (``E1224 21:16:14.831035  29760
#: file.cc:289] ...``), stack dumps, gloo's connection notes, C++'s own last words.
RUNTIME_LINE = re.compile(
    rb"^(?:[IWEF]\d{4} \d\d:\d\d:\d\d\.\d+\s+\d+ [^\]]+\]|\*\*\* |\s+@ +0x|\[Gloo\] "
    rb"|terminate called|  what\(\):)"
)
#: Program lines that end a runtime record's continuation lines.
PROGRAM_LINE = re.compile(rb"^(?:error: |loader: |Traceback |train: |\r)")


@dataclass(frozen=True)
class RunContext:
    """What a message about a multi-process run names: this process (``label``, "process K of
    N"), the coordinator's address and the timeouts (seconds)."""

    label: str
    count: int
    coordinator: str
    init_timeout_s: float
    peer_timeout_s: float


def explain(log: str, context: RunContext) -> str:
    """Why the runtime ended a process, from what it wrote (``log``), for ``error: LABEL: ...``."""
    unhealthy = re.search(r"stopped sending heartbeats\):\s*([\d,\s]+?)\s*\n\s*[A-Za-z]", log)
    if unhealthy:
        ids = re.findall(r"\d+", unhealthy.group(1))
        who = f"process {ids[0]}" if len(ids) == 1 else "processes " + ", ".join(ids)
        return (
            f"{who} stopped sending heartbeats for {context.peer_timeout_s:g} s (--peer-timeout): "
            "it ended or hangs; its own output says why"
        )
    if "Unexpected task registered" in log or ("INVALID_ARGUMENT" in log and "RegisterTask" in log):
        return (
            f"the coordinator at {context.coordinator} does not expect this process: it runs a "
            "run of fewer --num-processes; give every process the same --num-processes"
        )
    if "RegisterTask" in log or ("DEADLINE_EXCEEDED" in log and "Barrier" in log):
        return (
            f"not all {context.count} processes joined the coordinator at {context.coordinator} "
            f"within {context.init_timeout_s:g} s (--init-timeout): start every process with the "
            "same --coordinator and --num-processes, process 0 where the others can reach it"
        )
    if "coordination service" in log and ("UNAVAILABLE" in log or "Socket closed" in log):
        return (
            f"process 0 (the coordinator at {context.coordinator}) is gone: it ended or cannot be "
            "reached; its own output says why"
        )
    status = re.search(r"absl::Status: ([^\n]+)", log) or re.search(r"\] ([^\n]+)", log)
    if status:
        return f"the JAX runtime ended this process: {status.group(1).strip()[:300]}"
    return "the JAX runtime ended this process"


class _Relay:
    """Copies a child's stderr to this process's, but for the runtime's lines, which it keeps
    (the last :data:`KEPT_BYTES`); remembers whether the child wrote an ``error:`` line."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.pending = b""
        self.runtime = bytearray()
        self.said_error = False
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True, name="relay")
        self.thread.start()

    def _run(self) -> None:
        while True:
            ready, _, _ = select.select([self.fd], [], [], 0.1)
            if not ready:
                if self.stop.is_set():
                    break
                self._flush_partial()
                continue
            chunk = os.read(self.fd, 65536)
            if not chunk:
                break
            self._lines(chunk)
        self._lines(b"\n" if self.pending else b"")

    def _lines(self, chunk: bytes) -> None:
        """Relay the complete lines of ``chunk``: a runtime record and the lines after it in
        the same chunk (its message's continuation) are kept, not shown."""
        *lines, self.pending = re.split(rb"(?<=[\r\n])", self.pending + chunk)
        in_record = False
        out = bytearray()
        for line in lines:
            if RUNTIME_LINE.match(line):
                in_record = True
            elif PROGRAM_LINE.match(line) or not in_record:
                in_record = False
                self.said_error |= line.startswith(b"error: ")
                out += line
                continue
            self.runtime += line
        del self.runtime[:-KEPT_BYTES]
        if out:
            os.write(2, bytes(out))

    def _flush_partial(self) -> None:
        """Show a line still being written (a progress bar) unless it may be the runtime's."""
        if self.pending and not re.match(rb"^(?:[IWEF]\d|\*|\s+@|\[G|term|  w)", self.pending):
            os.write(2, self.pending)
            self.pending = b""


def _keep_log(runtime: bytes, label: str) -> str:
    """Write the runtime's lines to a new file in the temporary directory; its path."""
    name = f"dgcm-train-{socket.gethostname()}-process{label.split()[1]}-"
    handle, path = tempfile.mkstemp(prefix=name, suffix=".log")
    with os.fdopen(handle, "wb") as f:
        f.write(runtime)
    return path


def supervise(context: RunContext) -> None:
    """Fork: the child returns (and trains); this process relays its stderr and exits with its
    status, after one line saying why when the runtime ended it (see the module docstring).
    Call before JAX is imported."""
    sys.stdout.flush()
    sys.stderr.flush()
    read_fd, write_fd = os.pipe()
    parent = os.getpid()
    child = os.fork()
    if child == 0:
        os.close(read_fd)
        os.dup2(write_fd, 2)
        os.close(write_fd)
        die_with(parent)
        if os.getppid() != parent:  # the parent ended before the watch began
            os._exit(PARENT_GONE_EXIT)
        return
    os.close(write_fd)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the child from the terminal
    for forwarded in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(forwarded, lambda number, _: os.kill(child, number))
    relay = _Relay(read_fd)
    while True:
        try:
            _, status = os.waitpid(child, 0)
            break
        except InterruptedError:
            continue
    relay.stop.set()
    relay.thread.join(DRAIN_S)
    code = os.waitstatus_to_exitcode(status)
    if code != 0 and not relay.said_error:
        runtime = relay.runtime.decode(errors="replace")
        if runtime.strip():
            cause = explain(runtime, context)
            cause += f" (the runtime's log: {_keep_log(bytes(relay.runtime), context.label)})"
        elif code < 0:
            cause = f"ended by {signal.strsignal(-code) or f'signal {-code}'}"
        else:
            cause = f"ended with status {code} without saying why"
        print(f"error: {context.label}: {cause}", file=sys.stderr)
        sys.stderr.flush()
    os._exit(code if code >= 0 else 1)
