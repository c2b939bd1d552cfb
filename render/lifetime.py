"""Worker processes that end with the process they serve (no orphans after a kill)."""

from __future__ import annotations

import ctypes
import os
import select
import signal
import threading
import time

from render.tempfiles import pid_alive

PARENT_GONE_EXIT = 70  # the exit status of a process whose owner is gone (:func:`die_with`)
_PR_SET_PDEATHSIG = 1  # prctl(2) option: a signal for this process when its parent ends


def die_with(owner: int) -> None:
    """End this process as soon as process ``owner`` ends (a daemon thread waits on a pidfd of
    it, or polls where pidfds are missing), and with SIGKILL when this process's parent ends
    (Linux's parent-death signal)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: the thread below still watches the owner
        pass
    threading.Thread(target=_exit_when_gone, args=(owner,), daemon=True, name="owner").start()


def _exit_when_gone(owner: int) -> None:
    """Block until process ``owner`` ends, then end this process at once."""
    try:
        fd = os.pidfd_open(owner)
    except (AttributeError, OSError):  # no pidfds (old kernel, not Linux), or already gone
        while pid_alive(owner):
            time.sleep(0.2)
    else:
        select.select([fd], [], [])  # readable once the process has ended
    os._exit(PARENT_GONE_EXIT)
