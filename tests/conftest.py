"""Shared fixtures. Rendering runs off-screen through EGL (Mesa's llvmpipe on a CPU machine)."""

import atexit
import os
import shutil
import signal
import tempfile

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")

from pathlib import Path

import pytest

from configs.loader import load_config
from dgcmjax.network.bundled import BUNDLED_MODEL  # noqa: F401 (tests import it from here)

TEST_XLA_FLAGS = "--xla_backend_optimization_level=0"

# One persistent XLA compilation cache for the session (set before any test module imports JAX),
# in-process and in the subprocesses the tests start (they inherit the environment): the same
# smoke network is compiled by many tests and commands, and building a model runs a few hundred
# small eager programs. Fresh every session.
_JAX_CACHE = tempfile.mkdtemp(prefix="dgcm-test-jax-cache-")
atexit.register(shutil.rmtree, _JAX_CACHE, ignore_errors=True)
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", _JAX_CACHE)
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
# The tests' programs are compiled at XLA's backend optimisation level 0: the same programs (the
# same HLO, its semantics), LLVM's optimisation left out: 38 % less CPU for a cold smoke training
# run and 12 % slower steps. The speed figures come from the benchmark commands, run as users run
# them; tests that set a fake device count append theirs to these flags.
os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {TEST_XLA_FLAGS}".strip()

# A suite started in the background of a non-interactive shell inherits Ctrl-C ignored, and so
# would every command a test starts (an ignored signal stays ignored across exec); the tests that
# stop a command with Ctrl-C (tests/test_view.py) need it delivered, as from a terminal.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

REPO = Path(__file__).resolve().parents[1]
SMOKE = REPO / "configs" / "data" / "smoke.py"


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """``-n auto`` (pyproject.toml): one worker a core this process may run on, at most 4 (several
    tests start multi-process runs of their own)."""
    return max(1, min(4, len(os.sched_getaffinity(0))))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Test files that hold a slow test first, each file's tests in their order: the workers
    (one a file, ``--dist loadfile``) start on the minutes-long files and fill the end with the
    short ones, instead of one worker finishing a long file alone."""
    slow_files = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.path not in slow_files)  # a stable sort keeps the order


# The smoke data config shrunk to 30 samples in 3 shards (3 objects x 2 poses x 5 scales).
TINY_DATA = {
    "objects": "can,mug,box",
    "instances_per_class": 1,
    "poses_per_object": 2,
    "samples_per_shard": 10,
}
TINY_FLAGS = [f"--config.{k}={v}" for k, v in TINY_DATA.items()]  # the same, as overrides


def tiny_data_config(**overrides):
    """The tiny data config (``TINY_DATA``), with ``overrides``."""
    items = {**TINY_DATA, **overrides}
    return load_config(SMOKE, [f"--config.{k}={v}" for k, v in items.items()])


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    """A generated tiny dataset directory (read-only for tests: copy it to modify)."""
    from render.generate import generate

    out = tmp_path_factory.mktemp("tiny") / "data"
    generate(tiny_data_config(), out, workers=1, show_progress=False)
    return out
