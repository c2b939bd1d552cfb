"""The git commit of this checkout, for the figures a benchmark writes.

(``robot.ik_bench`` and ``dgcmjax.commands.bench_propose`` keep their own: they also run on
worktrees of older commits, which may lack this module.)
"""

from __future__ import annotations

import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def commit(directory: Path = REPO) -> str:
    """The 12-digit short hash of ``directory``'s HEAD, or 'unknown' outside a git checkout."""
    try:
        done = subprocess.run(
            ["git", "-C", str(directory), "rev-parse", "--short=12", "HEAD"],
            capture_output=True,
            text=True,
        )
    except OSError:  # no git
        return "unknown"
    return done.stdout.strip() if done.returncode == 0 else "unknown"
