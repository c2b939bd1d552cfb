"""Generation tasks that share one directory: leftovers, objects and manifest written once, and
a dataset's bytes a function of its config alone."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from conftest import REPO, SMOKE, TINY_FLAGS, tiny_data_config

import render.objects.spec as spec
from render.dataset import open_dataset
from render.generate import generate
from render.manifest import DatasetError
from render.tempfiles import HOST, publish_once, temp_owner, temp_path

# Runs render.generate with every sample's write slowed down, so its temporary shards stay in
# flight for seconds while another task starts, cleans leftovers and writes.
SLOW_WRITER = """
import sys, time
import render.shards as shards
delay, add = float(sys.argv.pop(1)), shards.ShardWriter.add
shards.ShardWriter.add = lambda self, *a: (time.sleep(delay), add(self, *a))[1]
from render.generate import main
raise SystemExit(main())
"""


def files_of(root: Path) -> dict[str, bytes]:
    """Every file under ``root`` (relative path -> bytes)."""
    return {
        str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()
    }


def generate_command(out: Path, *extra: str) -> list[str]:
    """render.generate's flags for the tiny config into ``out`` (after ``-m render.generate``)."""
    return [
        "--config",
        str(SMOKE),
        "--out",
        str(out),
        "--workers",
        "1",
        *TINY_FLAGS,
        *extra,
    ]


def test_tasks_started_at_once_into_one_directory_make_a_single_runs_bytes(tmp_path, tiny_dataset):
    """Task A (shards 0-1, slow writes) and task B (shard 2) start together: B cleans leftovers
    and publishes while A's temporary shards are in flight; both finish, and the directory is
    byte for byte the single run's (fixture ``tiny_dataset``, one process)."""
    out = tmp_path / "shared"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    a = subprocess.Popen(
        [sys.executable, "-c", SLOW_WRITER, "0.15", *generate_command(out, "--shard-index", "0-1")],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    b = subprocess.Popen(
        [sys.executable, "-m", "render.generate", *generate_command(out, "--shard-index", "2")],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    _, b_err = b.communicate(timeout=120)
    a_running_when_b_ended = a.poll() is None
    _, a_err = a.communicate(timeout=120)
    assert b.returncode == 0, b_err
    assert a.returncode == 0, a_err
    assert a_running_when_b_ended, "A's slow shards should still be in flight when B is done"
    assert files_of(out) == files_of(tiny_dataset)
    assert len(open_dataset(out)) == 30


def test_only_own_or_dead_leftovers_are_removed(tmp_path, tiny_dataset):
    """Temporaries of a live process on this host and of another host's recent writer stay;
    a dead process's and an old foreign one go."""
    root = tmp_path / "copy"
    shutil.copytree(tiny_dataset, root)
    (root / "shards" / "00001.zip").unlink()
    shard = root / "shards" / "00001.zip"
    live = subprocess.Popen(["sleep", "60"])
    dead = subprocess.Popen(["true"])
    dead.wait()
    try:
        kept = [
            temp_path(shard, live.pid),
            shard.with_name(f"00001.zip.tmp-{socket.gethostname()}.elsewhere-{os.getpid()}"),
            shard.with_name("00001.zip.tmp-12345"),  # no host: only by age
        ]
        gone = [
            temp_path(shard, dead.pid),
            temp_path(root / "manifest.json", dead.pid),
            temp_path(root / "objects" / "can-000.npz", os.getpid()),
            shard.with_name("00001.zip.tmp-otherhost-77"),
        ]
        for path in kept + gone:
            path.write_bytes(b"partial")
        day_and_more = time.time() - 25 * 3600
        os.utime(gone[-1], (day_and_more, day_and_more))
        generate(tiny_data_config(), root, workers=1, show_progress=False)
        for path in kept:
            assert path.read_bytes() == b"partial", path
        for path in gone:
            assert not path.exists(), path
    finally:
        live.kill()
        live.wait()
    assert shard.read_bytes() == (tiny_dataset / "shards" / "00001.zip").read_bytes()


def test_temporary_names_carry_host_and_pid(tmp_path):
    tmp = temp_path(tmp_path / "00003.zip", 4242)
    assert tmp.name == f"00003.zip.tmp-{HOST}-4242"
    assert temp_owner(tmp.name) == (HOST, 4242)
    assert temp_owner(f"{tmp.name}.77") == (HOST, 4242)  # a thread's
    assert temp_owner("00003.zip.tmp-4242") is None and temp_owner("00003.zip") is None


def test_dataset_bytes_do_not_depend_on_the_clock(tmp_path, tiny_dataset, monkeypatch):
    """The same config generated 400 days later (the clock moved) gives identical files."""
    real = time.time
    monkeypatch.setattr(time, "time", lambda: real() + 400 * 86400.0)
    generate(tiny_data_config(), tmp_path / "later", workers=1, show_progress=False)
    assert files_of(tmp_path / "later") == files_of(tiny_dataset)


def test_publish_once_creates_a_file_exactly_once(tmp_path):
    path = tmp_path / "manifest.json"
    created: list[bytes] = []
    barrier = threading.Barrier(8)

    def publish(i: int) -> None:
        barrier.wait()
        data = f"writer {i}".encode() * 1000
        if publish_once(path, data):
            created.append(data)

    threads = [threading.Thread(target=publish, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(created) == 1 and path.read_bytes() == created[0]
    assert [p.name for p in tmp_path.iterdir()] == ["manifest.json"]
    assert not publish_once(path, b"other") and path.read_bytes() == created[0]


def test_a_task_reuses_stored_objects_and_refuses_foreign_ones(tmp_path, tiny_dataset, monkeypatch):
    """Objects already in the directory (here without a manifest, as while another task is
    still starting) are loaded, not rebuilt; the manifest made from them is the same."""
    root = tmp_path / "copy"
    shutil.copytree(tiny_dataset, root)
    (root / "manifest.json").unlink()
    shutil.rmtree(root / "shards")

    def no_building(*args, **kwargs):
        raise AssertionError("an object stored under the same key was rebuilt")

    monkeypatch.setattr(spec, "make_procedural", no_building)
    generate(tiny_data_config(), root, workers=1, show_progress=False)
    assert files_of(root) == files_of(tiny_dataset)
    monkeypatch.undo()
    (root / "manifest.json").unlink()
    with pytest.raises(DatasetError, match=r"can-000\.npz.*another config"):
        generate(tiny_data_config(seed=5), root, workers=1, show_progress=False)


def test_objects_another_config_publishes_meanwhile_stop_the_manifest(tmp_path):
    """Task A plans (seed 0) while task B (seed 5) publishes its objects into the same directory:
    A refuses before writing a manifest that would describe B's objects."""
    from render.dataset_plan import plan_dataset, publish

    out = tmp_path / "data"
    plan = plan_dataset(tiny_data_config(), out, show_progress=False)
    generate(tiny_data_config(seed=5), out, workers=1, show_progress=False, shard_indices="0")
    (out / "manifest.json").unlink()  # B has not written its manifest yet
    with pytest.raises(DatasetError, match="just written from another object"):
        publish(plan, out)
    assert not (out / "manifest.json").exists()
