"""render.generate killed with SIGKILL leaves no process behind (its fork server and renderers
end with it), and a rerun finishes the dataset."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from conftest import REPO, SMOKE, TINY_FLAGS

from render.dataset import open_dataset


def descendants(pid: int) -> set[int]:
    """PIDs of every living process below ``pid`` (Linux's /proc children lists)."""
    found, todo = set(), [pid]
    while todo:
        parent = todo.pop()
        for task in Path(f"/proc/{parent}/task").glob("*"):
            try:
                children = (task / "children").read_text().split()
            except OSError:  # the task ended meanwhile
                continue
            for child in map(int, children):
                if child not in found:
                    found.add(child)
                    todo.append(child)
    return found


def alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie, which has ended, does not count)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(") ")[1][0] != "Z"
    except (OSError, IndexError):
        return False


def test_a_killed_generate_leaves_no_renderer_behind(tmp_path):
    out = tmp_path / "data"
    command = [sys.executable, "-m", "render.generate", "--config", str(SMOKE), "--out", str(out)]
    flags = ["--workers", "2", *TINY_FLAGS, "--config.poses_per_object=6"]
    main = subprocess.Popen(
        command + flags,
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 120
        while len(workers := descendants(main.pid)) < 3:  # the fork server and two renderers
            assert main.poll() is None, "generate ended before its workers were seen"
            assert time.monotonic() < deadline, f"no renderer started in 120 s: {workers}"
            time.sleep(0.05)
        main.send_signal(signal.SIGKILL)
        main.wait()
        deadline = time.monotonic() + 10
        while (left := [p for p in workers if alive(p)]) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not left, f"processes left 10 s after generate was killed: {left}"
    finally:
        if main.poll() is None:
            main.kill()
            main.wait()
    done = subprocess.run(
        command + flags, cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, check=True
    )
    assert done.returncode == 0 and len(open_dataset(out).manifest["objects"]) == 3
