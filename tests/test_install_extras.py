"""``pip install ".[infer]"`` proposes grasps with none of the other extras' packages.

The proposal commands run in a subprocess in which every package that only an extra brings
(read from pyproject.toml) fails to import, as it would on a robot computer without them.
"""

import json
import re
import subprocess
import sys
import tomllib

import numpy as np
from conftest import BUNDLED_MODEL, REPO

from dgcmjax.experience.database import ExperienceDB
from dgcmjax.experience.offline import render_views
from dgcmjax.experience.proposer import GraspProposer
from dgcmjax.network.loading import load_model, model_fingerprint
from render.camera import HSR_HEAD
from render.objects import make_procedural

# Distribution names whose import name differs.
IMPORT_NAMES = {"orbax-checkpoint": "orbax", "ml-collections": "ml_collections"}

BLOCKER = """
import importlib.abc, sys
BLOCKED = set(sys.argv.pop(1).split(","))
class Blocker(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"{name} is not installed (blocked by the test)")
sys.meta_path.insert(0, Blocker())
import runpy
module = sys.argv.pop(1)
try:
    runpy.run_module(module, run_name="__main__", alter_sys=True)
finally:
    loaded = sorted({m.split(".")[0] for m in sys.modules} & BLOCKED)
    print("LOADED-BLOCKED", ",".join(loaded), file=sys.stderr)
"""


def _requirement_name(requirement: str) -> str:
    return re.split(r"[<>=!~\[; ]", requirement, maxsplit=1)[0]


def extras_only_imports() -> list[str]:
    """Import names of the packages the other extras add to ``pip install ".[infer]"``."""
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    infer = project["dependencies"] + project["optional-dependencies"]["infer"]
    base = {_requirement_name(r) for r in infer}
    names = set()
    for requirements in project["optional-dependencies"].values():
        for r in requirements:
            name = _requirement_name(r)
            if name not in base and name != "dgcmjax":
                names.add(IMPORT_NAMES.get(name, name))
    return sorted(names)


def test_the_extras_hold_the_heavy_packages():
    blocked = extras_only_imports()
    for heavy in ("jax", "flax", "optax", "orbax", "mujoco", "coacd"):
        assert heavy in blocked


def _run(module: str, args: list[str]) -> subprocess.CompletedProcess:
    blocked = ",".join(extras_only_imports())
    return subprocess.run(
        [sys.executable, "-c", BLOCKER, blocked, module, *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_remember_and_propose_run_without_the_extras(tmp_path):
    mug = make_procedural("mug", 5, seed=0)
    stored, query = render_views([mug], views=2, seed=4)[0]
    for name, view in (("stored", stored), ("query", query)):
        np.save(tmp_path / f"{name}-depth.npy", view.depth)
        np.save(tmp_path / f"{name}-mask.npy", view.mask)
    grasp = {"T_cam_grasp": stored.T_cam_grasp.tolist(), "width": stored.width}
    (tmp_path / "grasp.json").write_text(json.dumps(grasp))
    K = HSR_HEAD
    common = ["--db", str(tmp_path / "db"), "--intrinsics", f"{K.fx},{K.fy},{K.cx},{K.cy}"]

    remember = _run(
        "dgcmjax.commands.remember",
        [
            *common,
            "--depth",
            str(tmp_path / "stored-depth.npy"),
            "--mask",
            str(tmp_path / "stored-mask.npy"),
            "--grasp",
            str(tmp_path / "grasp.json"),
            "--class-name",
            "mug",
        ],
    )
    assert remember.returncode == 0, remember.stderr
    assert "LOADED-BLOCKED \n" in remember.stderr
    out = tmp_path / "grasps.json"
    png = tmp_path / "grasps.png"
    propose = _run(
        "dgcmjax.commands.propose",
        [
            *common,
            "--depth",
            str(tmp_path / "query-depth.npy"),
            "--mask",
            str(tmp_path / "query-mask.npy"),
            "--json",
            str(out),
            "--png",
            str(png),
        ],
    )
    assert propose.returncode == 0, propose.stderr
    assert "LOADED-BLOCKED \n" in propose.stderr
    result = json.loads(out.read_text())
    assert result["model"] == str(BUNDLED_MODEL)  # the default --model is the bundled file
    assert png.stat().st_size > 0

    # The extras-free command's grasps are the library's, computed here with everything
    # installed on the same files (the bundled model's transfer accuracy: tests/test_propose.py).
    model = load_model(BUNDLED_MODEL)
    fingerprint = model_fingerprint(BUNDLED_MODEL)
    with ExperienceDB.open(tmp_path / "db", model_fingerprint=fingerprint, readonly=True) as db:
        expected = GraspProposer(model, db, k=10).propose(query.depth, query.mask, K.K)
    assert len(result["grasps"]) == len(expected.clusters)
    for got, want in zip(result["grasps"], expected.clusters, strict=True):
        np.testing.assert_allclose(got["T_cam_grasp"], want.T_cam_grasp, rtol=0, atol=1e-12)
