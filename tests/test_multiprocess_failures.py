"""A multi-process run that cannot go on ends every process in one line, within a bounded time:
a process that never arrives, a coordinator port in use, processes
started with another process count or config, a process killed mid-run. The coordinator listens
on the --coordinator address (or --bind) only. Every run is ``python train.py`` on 127.0.0.1,
so what is checked is what a user sees: exit codes, stderr, listening sockets."""

import ipaddress
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import REPO

from dgcmjax.training import distributed, supervisor

SMOKE_TRAIN = REPO / "configs" / "train" / "smoke.py"
STARTUP_S = 90  # for a train.py process to import JAX and reach the run on a loaded machine
RUNTIME_NOISE = ("Traceback", "Check failure", "*** ", "    @ ", "F1224", "absl::", "terminate")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def command(workdir: Path, port: int, k: int, n: int, *extra: str) -> list[str]:
    return [
        sys.executable,
        str(REPO / "train.py"),
        "--config",
        str(SMOKE_TRAIN),
        "--workdir",
        str(workdir),
        "--coordinator",
        f"127.0.0.1:{port}",
        "--num-processes",
        str(n),
        "--process-id",
        str(k),
        *extra,
    ]


def start(cmd: list[str], log: Path) -> subprocess.Popen:
    env = {**os.environ, "DGCMJAX_ALLOCATOR": "system", "PYTHONPATH": str(REPO)}
    env["TMPDIR"] = str(log.parent)  # where a failure's runtime log goes
    with log.open("w") as err:
        return subprocess.Popen(
            cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True
        )


def finish(process: subprocess.Popen, log: Path, timeout_s: float) -> tuple[int, list[str]]:
    """(exit code, stderr's lines but the progress bar's), killing the process group if it
    runs past ``timeout_s`` (a test failure: the end was not bounded)."""
    try:
        code = process.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()
        pytest.fail(f"still running after {timeout_s} s:\n{log.read_text()[-3000:]}")
    lines = [
        line
        for line in log.read_text().replace("\r", "\n").splitlines()
        if line.strip() and not line.startswith("train:")
    ]
    return code, lines


def one_clean_line(lines: list[str]) -> str:
    """The single ``error:`` line of a process's stderr, which holds nothing of the runtime."""
    text = "\n".join(lines)
    assert len(lines) == 1 and lines[0].startswith("error: "), text
    assert not any(noise in text for noise in RUNTIME_NOISE), text
    return lines[0]


def listeners(port: int) -> set[str]:
    """The addresses with a socket listening on TCP ``port`` (from /proc/net/tcp and tcp6)."""
    found = set()
    for table, width in (("tcp", 8), ("tcp6", 32)):
        for row in Path(f"/proc/net/{table}").read_text().splitlines()[1:]:
            local, state = row.split()[1], row.split()[3]
            address, _, hex_port = local.partition(":")
            if state != "0A" or int(hex_port, 16) != port:
                continue
            words = [address[i : i + 8] for i in range(0, width, 8)]  # host-order 32-bit words
            raw = b"".join(bytes.fromhex(w)[::-1] for w in words)
            found.add(str(ipaddress.ip_address(raw)))
    return found


# ------------------------------------------------------------------ joining and listening


def test_lone_processes_listen_where_told_and_end_in_one_line(tmp_path):
    """With ``--coordinator 127.0.0.1:PORT`` the coordinator listened on
    every interface (``*:PORT``), and a process whose peers never came waited JAX's 300 s, then
    aborted with a stack dump. It listens on 127.0.0.1 only (or the ``--bind`` address), and
    ends after ``--init-timeout`` with one line saying who did not join; so does a process
    whose coordinator never comes. The three lone processes run at once (each mostly waits)."""
    coordinators = {}  # bind address (None: the --coordinator one) -> (port, log, process)
    for bind in (None, "127.0.0.2"):
        port = free_port()
        extra = ["--init-timeout", "8"] + (["--bind", f"{bind}:{port}"] if bind else [])
        log = tmp_path / f"process-0-bind-{bind}.txt"
        process = start(command(tmp_path / f"run-{bind}", port, 0, 2, *extra), log)
        coordinators[bind] = (port, log, process)
    lone_log = tmp_path / "process-1.txt"
    started = time.monotonic()
    lone_cmd = command(tmp_path / "run-lone", free_port(), 1, 2, "--init-timeout", "8")
    lone = start(lone_cmd, lone_log)
    try:
        seen: dict[str | None, set[str]] = {bind: set() for bind in coordinators}
        deadline = time.monotonic() + STARTUP_S
        while time.monotonic() < deadline:
            waiting = [
                b for b, (_, _, p) in coordinators.items() if not seen[b] and p.poll() is None
            ]
            if not waiting:
                break
            for bind in waiting:
                seen[bind] = listeners(coordinators[bind][0])
            time.sleep(0.1)
        for bind in coordinators:
            want = {ipaddress.ip_address(bind or "127.0.0.1")}
            got = {ipaddress.ip_address(a) for a in seen[bind]}
            got = {a.ipv4_mapped or a if a.version == 6 else a for a in got}
            assert got == want, f"listening on {seen[bind]} (want only {want})"
    finally:
        try:
            ends = {
                b: finish(p, log, STARTUP_S + 8 + 30) for b, (_, log, p) in coordinators.items()
            }
            lone_code, lone_lines = finish(lone, lone_log, STARTUP_S + 40)
        finally:  # a failed finish leaves no process of the others behind
            for process in [*(p for _, _, p in coordinators.values()), lone]:
                if process.poll() is None:
                    os.killpg(process.pid, signal.SIGKILL)
                    process.wait()
    for code, lines in ends.values():
        assert code == 1
        line = one_clean_line(lines)
        assert line.startswith("error: process 0 of 2: not all 2 processes joined the coordinator")
        assert "within 8 s (--init-timeout)" in line
    assert lone_code == 1 and time.monotonic() - started < STARTUP_S + 40
    line = one_clean_line(lone_lines)
    assert line.startswith("error: process 1 of 2: not all 2 processes joined")


def test_a_coordinator_port_in_use_is_refused_in_one_line(tmp_path):
    """A coordinator port already in use made process 0 segfault once. It is
    refused before the runtime binds, exit 2."""
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        log = tmp_path / "process-0.txt"
        code, lines = finish(start(command(tmp_path / "run", port, 0, 2), log), log, STARTUP_S)
    assert code == 2
    line = one_clean_line(lines)
    assert f"--coordinator 127.0.0.1:{port}: port {port} is already in use" in line


@pytest.mark.parametrize(
    ("second", "messages"),
    [
        (
            ["--num-processes", "3"],
            [
                "process 0 of 2: process 1 was started with --num-processes 3 and this one with 2",
                "process 1 of 3: this process was started with --num-processes 3 and process 0",
            ],
        ),
        (
            ["--config.lr=0.01"],
            [
                "process 0 of 2: process 1 runs another config (file and overrides) than this one",
                "process 1 of 2: this process runs another config (file and overrides) than",
            ],
        ),
    ],
    ids=["process-count", "config"],
)
def test_processes_started_differently_refuse_to_run_together(tmp_path, second, messages):
    """Process 0 with ``--num-processes 2`` and process 1 with 3 trained
    together as 2 processes. Every process compares the others' process count, config
    fingerprint and code fingerprint at the start, and each refuses in one line, exit 2."""
    port = free_port()
    logs = [tmp_path / f"process-{k}.txt" for k in (0, 1)]
    first = command(tmp_path / "run", port, 0, 2, "--init-timeout", "30")
    other = command(tmp_path / "run", port, 1, 2, "--init-timeout", "30")
    if second[0] == "--num-processes":
        other[other.index("--num-processes") + 1] = second[1]
    else:
        other += second
    processes = [start(first, logs[0]), start(other, logs[1])]
    for process, log, message in zip(processes, logs, messages, strict=True):
        code, lines = finish(process, log, STARTUP_S + 60)
        assert code == 2, lines
        assert message in one_clean_line(lines)


# ------------------------------------------------------------------ pieces, without processes


def test_what_ended_a_process_is_named_from_the_runtimes_own_words():
    """The supervisor's reading of the runtime's fatal records (their text as jaxlib 0.10.2
    writes them)."""
    context = supervisor.RunContext("process 0 of 2", 2, "10.0.0.1:1234", 120, 60)
    heartbeats = (
        "E1224 21:16:14.831035   29760 coordination_service.cc:1549] [9121] Use error polling "
        "to propagate the following error to all tasks: UNAVAILABLE: The following tasks are "
        "unhealthy (stopped sending heartbeats):\n1\nThe tasks have crashed. Check the task "
        "logs for an earlier error.\n"
    )
    assert supervisor.explain(heartbeats, context).startswith(
        "process 1 stopped sending heartbeats for 60 s (--peer-timeout)"
    )
    join = (
        "F1224 21:15:49.344655   29539 client.h:80] Terminating process because the JAX "
        "distributed service detected fatal errors. absl::Status: DEADLINE_EXCEEDED: Deadline "
        "Exceeded\n\nRPC: /xla.coordination.CoordinationService/RegisterTask\n"
    )
    assert supervisor.explain(join, context).startswith(
        "not all 2 processes joined the coordinator at 10.0.0.1:1234 within 120 s"
    )
    gone = (
        "F1224 21:27:54.148069   32054 client.h:80] Terminating process because ... "
        "absl::Status: UNAVAILABLE: Failed to send RPC to coordination service. Either the "
        "leader task was preempted/died/restarted unexpectedly\n:UNKNOWN:Error received from "
        'peer  {grpc_message:"Socket closed", grpc_status:14}\n'
    )
    assert supervisor.explain(gone, context).startswith(
        "process 0 (the coordinator at 10.0.0.1:1234) is gone"
    )
    stranger = "absl::Status: INVALID_ARGUMENT: Unexpected task registered with task_name=x\n"
    assert "does not expect this process" in supervisor.explain(stranger, context)
    other = "F1224 1:2:3.4 5 x.cc:1] boom. absl::Status: INTERNAL: something else\n"
    assert supervisor.explain(other, context).endswith("INTERNAL: something else")


def test_the_relay_shows_the_program_and_keeps_the_runtimes_lines(capfd):
    """Runtime records (and their continuation lines, and stack dumps) are kept from the
    terminal; the program's lines, progress bar included, pass."""
    read_fd, write_fd = os.pipe()
    relay = supervisor._Relay(read_fd)
    os.write(write_fd, b"train:  10%|#  | 1/10\r")
    os.write(
        write_fd,
        b"E1224 21:16:14.831035   29760 x.cc:1] tasks are unhealthy (stopped sending "
        b"heartbeats):\n1\nThe tasks have crashed.\n",
    )
    os.write(write_fd, b"*** Check failure stack trace: ***\n    @     0x7ff7b0a40634  absl::f()\n")
    os.write(write_fd, b"loader: a worker died\n")
    os.close(write_fd)
    relay.thread.join(10)
    err = capfd.readouterr().err
    assert err == "train:  10%|#  | 1/10\rloader: a worker died\n"
    kept = relay.runtime.decode()
    assert "stopped sending heartbeats" in kept and "\n1\n" in kept and "0x7ff7b0a40634" in kept
    assert not relay.said_error
    os.close(read_fd)


def test_a_difference_in_code_or_config_names_the_process():
    first = {"processes": 3, "config": "a" * 64, "code": "c" * 64}
    assert distributed._difference(2, first, first, 0) is None
    code = distributed._difference(2, {**first, "code": "d" * 64}, first, 0)
    assert code.startswith("process 2 runs another code (dgcmjax sources) than this one")
    config = distributed._difference(1, {**first, "config": "b" * 64}, first, 1)
    assert config.startswith("this process runs another config (file and overrides) than process")


def test_the_code_fingerprint_follows_every_source_file(tmp_path):
    for package in distributed.CODE_PACKAGES:
        (tmp_path / package).mkdir()
        (tmp_path / package / "a.py").write_text("x = 1\n")
    before = distributed.code_fingerprint(tmp_path)
    assert distributed.code_fingerprint(tmp_path) == before
    (tmp_path / "render" / "a.py").write_text("x = 2\n")
    assert distributed.code_fingerprint(tmp_path) != before


def test_bad_multi_process_flags_are_one_line_and_exit_2(tmp_path, capsys):
    from dgcmjax.commands import train

    base = ["--config", str(SMOKE_TRAIN), "--workdir", str(tmp_path / "run")]
    cases = [
        (["--coordinator", "127.0.0.1:70000", "--num-processes", "2", "--process-id", "0"], "port"),
        (["--bind", "127.0.0.1:5"], "--bind HOST:PORT only goes with --coordinator"),
        (
            ["--coordinator", "127.0.0.1:5", "--num-processes", "2", "--process-id", "0"]
            + ["--init-timeout", "0"],
            "--init-timeout must be at least 1 second",
        ),
    ]
    for flags, message in cases:
        assert train.main([*base, *flags]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1 and message in err, err
    assert not (tmp_path / "run").exists()


# ------------------------------------------------------------------ a process lost mid-run


@pytest.fixture(scope="module")
def tiny64(tmp_path_factory) -> Path:
    from configs.loader import load_config
    from render.generate import generate

    root = tmp_path_factory.mktemp("tiny64") / "data"
    flags = ["--config.crop_size=64", "--config.instances_per_class=1"]
    flags += ["--config.poses_per_object=2", "--config.samples_per_shard=10"]
    generate(load_config(REPO / "configs" / "data" / "smoke.py", flags), root, workers=1)
    return root


def _logged(workdir: Path) -> int:
    path = workdir / "metrics.jsonl"
    rows = path.read_text().splitlines() if path.exists() else []
    return max((json.loads(r)["step"] for r in rows if r.endswith("}")), default=0)


@pytest.mark.slow  # two pairs of processes compiling the step: two to four minutes
@pytest.mark.parametrize("killed", [1, 0], ids=["process-1", "coordinator"])
def test_a_process_killed_mid_run_ends_the_other_in_one_line(tmp_path, tiny64, killed):
    """Killing process 1 ended process 0 after 73 s in a JaxRuntimeError and
    a C++ check-failure abort with a stack dump (exit 134); killing the coordinator aborted
    process 1 at once. The other process now ends within ``--peer-timeout`` (10 s here) and a
    margin, exit 1, with one line naming the lost process."""
    port = free_port()
    extra = ["--config.data.dir=" + str(tiny64), "--config.input_pipeline=host"]
    extra += ["--init-timeout", "120", "--peer-timeout", "10", "--config.steps=1000"]
    extra += ["--config.log_every=1", "--config.checkpoint_every=100000"]
    extra += ["--config.eval_every=100000", "--config.holdout_per_class=0"]
    logs = [tmp_path / f"process-{k}.txt" for k in (0, 1)]
    processes = [start(command(tmp_path / "run", port, k, 2, *extra), logs[k]) for k in (0, 1)]
    survivor = 1 - killed
    try:
        deadline = time.monotonic() + 2 * STARTUP_S + 120
        while _logged(tmp_path / "run") < 2:
            assert all(p.poll() is None for p in processes), [log.read_text() for log in logs]
            assert time.monotonic() < deadline, "the two processes logged no step 2"
            time.sleep(0.2)
        os.killpg(processes[killed].pid, signal.SIGKILL)
        killed_at = time.monotonic()
        code, lines = finish(processes[survivor], logs[survivor], 10 + 30)
        took = time.monotonic() - killed_at
    finally:
        for p in processes:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    assert code == 1 and took < 10 + 30
    line = one_clean_line(lines)
    if killed == 1:
        assert line.startswith("error: process 0 of 2: process 1 stopped sending heartbeats")
    else:
        assert line.startswith(
            f"error: process 1 of 2: process 0 (the coordinator at 127.0.0.1:{port}) is gone"
        )
