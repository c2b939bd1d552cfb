"""The 3D view: proposals (``python -m dgcmjax.commands.view``) and trial replays (``evaluate.py
trials --view``), served by viser and looked at in headless Chromium.

The browser checks take a screenshot of the page and find the scene in it: most pixels differ
from the page's background, and a node of a known colour shows up where a pinhole camera at the
view's initial camera pose (three.js's default vertical field of view, 75 degrees) projects it.
Chromium is the Debian package ``chromium`` (``scripts/setup.sh`` installs it).
"""

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from conftest import BUNDLED_MODEL, REPO
from PIL import Image

from dgcmjax.commands import propose, view
from dgcmjax.experience.database import ExperienceDB
from dgcmjax.experience.offline import render_views
from dgcmjax.network.loading import load_model, model_fingerprint
from dgcmjax.viewer import proposals as pv
from dgcmjax.viewer import shapes
from dgcmjax.viewer.server import BACKGROUND, ViewerError, check_address
from render.camera import HSR_HEAD, project
from render.objects import make_procedural

SMOKE_TRIALS = REPO / "configs" / "trials" / "smoke.py"
WINDOW = (1200, 800)  # screenshot width, height in pixels
FOV_DEG = 75.0  # viser's initial camera: three.js's default vertical field of view
SERVE_TIMEOUT_S = 300  # for the viewer to print its URL and answer HTTP (a cold machine)
BROWSER_TIMEOUT_S = 180  # for one Chromium screenshot


# ------------------------------------------------------------------------------- the browser


def chromium() -> str:
    """The Chromium executable; the test fails (not skips) without one."""
    for name in ("chromium", "chromium-browser"):
        path = shutil.which(name)
        if path:
            return path
    pytest.fail(
        "headless Chromium is missing: run bash scripts/setup.sh (it installs the Debian "
        "package chromium) to test the 3D view"
    )


def screenshot(url: str, out: Path, accept, tries: int = 5) -> np.ndarray:
    """(H, W, 3) uint8 screenshot of ``url`` in headless Chromium (software WebGL), taken again
    (up to ``tries`` times, each with more page time) until ``accept(image)`` holds: a browser
    started on a loaded machine (the suite's other workers) can give up before the page has
    drawn. Every browser process is killed before returning."""
    image = None
    for attempt in range(tries):
        png = out / f"shot-{attempt}.png"
        command = [
            chromium(),
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            f"--user-data-dir={out / f'chromium-{attempt}'}",
            "--use-angle=swiftshader",  # WebGL on the CPU: without these two headless Chromium
            "--enable-unsafe-swiftshader",  # falls back to a slow, deprecated path or none
            f"--window-size={WINDOW[0]},{WINDOW[1]}",
            # ms of page time to load, connect and draw: more at each try, for a server slowed
            # by a loaded machine (a shot taken before the server's messages have all arrived
            # shows an empty panel and pale colours)
            f"--virtual-time-budget={20000 * (attempt + 1)}",
            f"--screenshot={png}",
            url,
        ]
        browser = subprocess.Popen(
            command,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,  # its own process group: its helpers die with it
        )
        try:
            browser.wait(timeout=BROWSER_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            pass
        finally:
            _kill_group(browser)
        if png.exists():
            image = np.asarray(Image.open(png).convert("RGB"))
            if accept(image):
                return image
    assert image is not None, f"Chromium wrote no screenshot of {url} in {tries} tries"
    return image


def _kill_group(process: subprocess.Popen) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.pid, signal.SIGKILL)
    process.wait(timeout=30)


class Served:
    """A command that serves the view: started in its own process group, its URL read from
    its output, polled until it answers; stopped with SIGINT (Ctrl-C) on exit, killed if it
    does not stop, so nothing outlives the test."""

    def __init__(self, command: list[str]) -> None:
        self.process = subprocess.Popen(
            command,
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,
        )
        self.lines: list[str] = []
        self.url: str | None = None
        found = threading.Event()

        def read() -> None:
            for line in self.process.stdout:
                self.lines.append(line)
                if line.startswith("3D view: http://"):
                    self.url = line.split()[2]
                    found.set()
            found.set()  # the output ended

        threading.Thread(target=read, daemon=True).start()
        found.wait(SERVE_TIMEOUT_S)
        if self.url is None:
            self.stop()
            pytest.fail("the view printed no URL:\n" + "".join(self.lines[-30:]))
        deadline = time.monotonic() + SERVE_TIMEOUT_S
        while True:
            try:
                with urllib.request.urlopen(self.url, timeout=10) as response:
                    if response.status == 200:
                        break
            except OSError:
                pass
            if time.monotonic() > deadline or self.process.poll() is not None:
                self.stop()
                pytest.fail(f"the view at {self.url} does not answer:\n" + "".join(self.lines))
            time.sleep(0.5)

    def stop(self) -> int | None:
        """Ctrl-C, then its exit code (None when it had to be killed)."""
        if self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGINT)
            try:
                return self.process.wait(timeout=60)
            except subprocess.TimeoutExpired:
                _kill_group(self.process)
                return None
        return self.process.returncode

    def __enter__(self) -> "Served":
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def pixel_of(point: np.ndarray, position: np.ndarray, look_at: np.ndarray) -> np.ndarray:
    """(x, y) pixel of a world point seen by a z-up pinhole camera at ``position`` looking at
    ``look_at`` with the vertical field of view ``FOV_DEG`` over a ``WINDOW`` image."""
    forward = (look_at - position) / np.linalg.norm(look_at - position)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    p = point - position
    f = 0.5 * WINDOW[1] / np.tan(np.radians(FOV_DEG) / 2)
    return np.array(
        [
            0.5 * WINDOW[0] + f * (p @ right) / (p @ forward),
            0.5 * WINDOW[1] - f * (p @ up) / (p @ forward),
        ]
    )


def not_background(image: np.ndarray) -> np.ndarray:
    return np.abs(image.astype(int) - np.array(BACKGROUND)).sum(axis=-1) > 30


# ------------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def proposal_run(tmp_path_factory) -> Path:
    """A grasps.json of ``python -m dgcmjax.commands.propose`` for a mug, from a database of two
    views each of a can and a mug (the query's depth and mask next to it)."""
    root = tmp_path_factory.mktemp("proposal")
    objects = [make_procedural(name, 5, seed=0) for name in ("can", "mug")]
    views = render_views(objects, views=3, seed=4)
    model = load_model(BUNDLED_MODEL)
    db = ExperienceDB.create(
        root / "db",
        model_fingerprint(BUNDLED_MODEL),
        model.config.descriptor_dim,
        model.config.crop_size,
    )
    for per_object in views:
        for v in per_object[:2]:
            db.add_group(v.experience_group(model))
    db.close()
    query = views[1][2]
    np.save(root / "depth.npy", query.depth)
    np.save(root / "mask.npy", query.mask)
    K = HSR_HEAD
    args = ["--db", str(root / "db"), "--depth", str(root / "depth.npy")]
    args += ["--mask", str(root / "mask.npy"), "--intrinsics", f"{K.fx},{K.fy},{K.cx},{K.cy}"]
    assert propose.main([*args, "--json", str(root / "grasps.json")]) == 0
    return root / "grasps.json"


@pytest.fixture(scope="module")
def trial_log(tmp_path_factory) -> tuple[Path, list[str]]:
    """(records file, the evaluate.py arguments that wrote it): one heightmap trial on a can."""
    from robot import evaluate

    out = tmp_path_factory.mktemp("trials")
    args = ["trials", "--config", str(SMOKE_TRIALS), "--method", "heightmap", "--out", str(out)]
    args += ["--objects", "can", "--config.poses_per_object=1"]
    assert evaluate.main(args) == 0
    return out / "trials-heightmap.jsonl", args


# ------------------------------------------------------------------------------- shapes


def _volume(mesh: shapes.Mesh) -> float:
    v, f = mesh
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6)


def _closed(mesh: shapes.Mesh) -> bool:
    """Every directed edge once, and its reverse once: closed and consistently wound."""
    edges = Counter((int(t[i]), int(t[(i + 1) % 3])) for t in mesh[1] for i in range(3))
    return all(n == 1 and edges[(b, a)] == 1 for (a, b), n in edges.items())


def test_meshes_are_closed_outward_and_of_the_analytic_volume():
    cases = [
        (shapes.box_mesh([0.1, 0.2, 0.3]), 8 * 0.1 * 0.2 * 0.3, 1e-12),
        (shapes.cylinder_mesh(0.05, 0.1, 256), np.pi * 0.05**2 * 0.2, 1e-3),
        (shapes.sphere_mesh(np.array([0.1, 0.2, 0.3]), 128), 4 / 3 * np.pi * 0.006, 2e-3),
        (
            shapes.sphere_mesh(np.full(3, 0.03), 128, half_length=0.1),
            4 / 3 * np.pi * 0.03**3 + np.pi * 0.03**2 * 0.2,
            2e-3,
        ),
    ]
    for mesh, volume, rtol in cases:
        assert _closed(mesh)
        assert _volume(mesh) == pytest.approx(volume, rel=rtol)  # positive: faces wound outward


def test_the_gripper_opens_its_width_along_x_and_approaches_along_z():
    width = 0.062
    vertices, _ = shapes.gripper_mesh(width)
    # The fingers' inner faces are the vertices nearest the axis at the fingertip's height.
    tips = vertices[np.isclose(vertices[:, 2], shapes.FINGER_TIP)]
    assert np.min(np.abs(tips[:, 0])) == pytest.approx(width / 2)
    assert vertices[:, 2].max() == pytest.approx(shapes.FINGER_TIP)  # nothing ahead of the tips
    assert vertices[:, 2].min() < -shapes.FINGER_BACK  # palm and stem behind the fingers
    assert np.abs(vertices[:, 1]).max() == pytest.approx(shapes.FINGER_DEPTH / 2)
    R = shapes.R_WORLD_CAMERA
    assert np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(R @ [0, 1, 0], [0, 0, -1])  # image down is world down
    w, x, y, z = shapes.wxyz(R)
    assert np.allclose(  # the quaternion turns vectors as R does
        [1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)], R[:, 0]
    )


def test_score_colours_run_from_violet_to_yellow_relative_to_the_best():
    colours = shapes.score_colours(np.array([2.0, 1.0, 0.0]))
    assert colours[0].tolist() == [253, 231, 37]
    assert colours[2].tolist() == [68, 1, 84]
    assert colours[1].tolist() == [33, 145, 140]


# ------------------------------------------------------------------------------- proposals


def test_the_proposal_view_holds_the_query_its_rois_and_the_experiences(proposal_run):
    data = json.loads(proposal_run.read_text())
    loaded = pv.load_proposal_view(proposal_run)
    depth = np.load(proposal_run.parent / "depth.npy")
    mask = np.load(proposal_run.parent / "mask.npy")
    assert loaded.on_object.sum() == np.count_nonzero(mask & (depth > 0))
    # The object points are the mask's pixels seen through the query's intrinsics.
    uv = project(loaded.points[loaded.on_object], HSR_HEAD.K)
    pixels = np.floor(uv).astype(int)
    assert np.allclose(uv - pixels, 0.5, atol=1e-6)
    assert mask[pixels[:, 1], pixels[:, 0]].all()
    assert len(loaded.proposals) == len(data["proposals"]) > 0
    from scipy.spatial import cKDTree

    object_points = cKDTree(loaded.points[loaded.on_object])
    for p, row in zip(loaded.proposals, data["proposals"], strict=True):
        assert len(p.roi_points) == row["roi_pixels"] > 0
        # Every matched input ROI point lies on the query object (the crop resamples the image).
        assert object_points.query(p.roi_points)[0].max() < 0.005
    with ExperienceDB.open(proposal_run.parent / "db") as db:
        for eid, e in loaded.experiences.items():
            assert db.get(eid).class_name == e.class_name
            points, in_roi = pv.experience_points(e)
            assert len(points) == np.count_nonzero(e.mask & (e.depth_crop > 0))
            assert in_roi.sum() == np.count_nonzero(e.roi & (e.depth_crop > 0))
    assert {p.experience_id for p in loaded.proposals} <= set(loaded.experiences)


def test_the_view_command_turns_bad_input_into_one_message(proposal_run, tmp_path, capsys):
    data = json.loads(proposal_run.read_text())
    cases = {}
    cases["missing.json"] = (None, "does not exist")
    cases["not-json.json"] = ("{", "is not a JSON file")
    old = {k: v for k, v in data.items() if k != "query"}
    cases["old.json"] = (json.dumps(old), "run python -m dgcmjax.commands.propose --json again")
    gone = {**data, "paths": {}, "db": str(tmp_path / "nowhere")}
    cases["gone.json"] = (json.dumps(gone), "is gone")
    moved = {**data, "query": {**data["query"], "mask": str(tmp_path / "nope.npy")}}
    cases["moved.json"] = (json.dumps(moved), "does not exist")
    for name, (text, message) in cases.items():
        if text is not None:
            (tmp_path / name).write_text(text)
        assert view.main([str(tmp_path / name), "--port", "0"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and message in err and "Traceback" not in err
    assert view.main([str(proposal_run), "--port", "70000"]) == 2
    assert "--port must be in 0..65535" in capsys.readouterr().err
    assert view.main([str(proposal_run), "--host", "no-such-host.invalid"]) == 2
    assert "is not an address of this machine" in capsys.readouterr().err
    with pytest.raises(ViewerError, match="cannot listen"):
        check_address("192.0.2.1", 0)  # TEST-NET-1: never this machine's address


CRAFTED = {  # each was a traceback (or a view of a 0-focal-length camera)
    "intrinsics-short": (("query", "intrinsics"), [1, 2, 3], "four numbers fx, fy, cx, cy"),
    "intrinsics-text": (("query", "intrinsics"), "abc", "intrinsics must be a list"),
    "intrinsics-number": (("query", "intrinsics"), 5, "intrinsics must be a list"),
    "intrinsics-zero": (("query", "intrinsics"), [0, 0, 0, 0], "with fx, fy > 0"),
    "intrinsics-off-image": (("query", "intrinsics"), [538, 538, 31530, 233], "principal point"),
    "depth-number": (("query", "depth"), 5, "query.depth must be a file path"),
    "mask-null": (("query", "mask"), None, "query.mask must be a file path"),
    "depth-bool": (("query", "depth"), "bool.npy", "holds booleans"),
    "paths-text": (("paths",), "zzz", "paths must be an object"),
    "grasps-text": (("grasps",), "zzz", "grasps must be a list"),
    "experience-id-huge": (("proposals", 0, "experience_id"), 10**30, "must be an experience id"),
    "experience-id-text": (("failures",), [{"experience_id": "x", "reason": "r"}], "experience id"),
    "width-huge": (("proposals", 0, "width"), 10**400, "width must be a finite number > 0"),
    "width-negative": (("grasps", 0, "width"), -0.05, "width must be a finite number > 0"),
    "roi-nan": (("proposals", 0, "roi_input_points"), [[0.0, float("nan"), 0.5]], "NaN"),
    "roi-pairs": (("proposals", 0, "roi_input_points"), [[0.0, 0.5]], "[x, y, z] points"),
}


@pytest.mark.parametrize("case", sorted(CRAFTED))
def test_crafted_grasps_json_fields_are_one_message(
    proposal_run, tmp_path, capsys, monkeypatch, case
):
    """A grasps.json whose fields were edited is refused in one line, exit 2, before a server
    starts (the intrinsics were parsed outside the block that turns errors into one line)."""
    from dgcmjax.viewer import server

    def no_server(*args, **kwargs):
        raise AssertionError(f"the view started a server for the crafted {case}")

    monkeypatch.setattr(server, "start_server", no_server)
    data = json.loads(proposal_run.read_text())
    np.save(tmp_path / "bool.npy", np.load(proposal_run.parent / "mask.npy"))
    where, value, message = CRAFTED[case]
    if value == "bool.npy":
        value = str(tmp_path / "bool.npy")
    node = data
    for key in where[:-1]:
        node = node[key]
    node[where[-1]] = value
    crafted = tmp_path / "crafted.json"
    crafted.write_text(json.dumps(data))
    assert view.main([str(crafted), "--port", "0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1, err
    assert message in err and "Traceback" not in err, err


def test_the_dropdown_shows_one_proposal_with_its_experience_or_the_overview(proposal_run):
    from dgcmjax.viewer.server import start_server

    loaded = pv.load_proposal_view(proposal_run)
    server = start_server("127.0.0.1", 0)
    try:
        scene = pv.show_proposals(server, loaded)
        assert scene.selected == pv.OVERVIEW
        assert all(node.visible for node in scene.grasp_nodes)
        assert all(n.visible for nodes in scene.experience_nodes.values() for n in nodes)
        assert not any(n.visible for nodes in scene.proposal_nodes for n in nodes)
        k = len(loaded.proposals) - 1
        scene.select(scene.options[1 + k])
        eid = loaded.proposals[k].experience_id
        assert not any(node.visible for node in scene.grasp_nodes)
        for j, nodes in enumerate(scene.proposal_nodes):
            assert all(n.visible == (j == k) for n in nodes)
        assert len(scene.proposal_nodes[k]) == 2  # its gripper and the input ROI matched
        for other, nodes in scene.experience_nodes.items():
            assert all(n.visible == (other == eid) for n in nodes)
        # The experience sits in its slot beside the query: its crop's centroid moved there.
        points, _ = pv.experience_points(loaded.experiences[eid])
        frame = scene.experience_nodes[eid][0]
        placed = shapes.R_WORLD_CAMERA @ points.mean(axis=0) + frame.position
        np.testing.assert_allclose(placed, scene.slot_position(scene.slots[eid]), atol=1e-5)
    finally:
        server.stop()


def test_a_port_in_use_moves_to_the_next_free_one(capsys):
    import socket

    from dgcmjax.viewer.server import start_server, url

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        server = start_server("127.0.0.1", port)
        try:
            assert server.get_port() != port
            assert url(server) == f"http://127.0.0.1:{server.get_port()}"
            assert (
                f"port {port} is in use; serving on {server.get_port()}" in capsys.readouterr().out
            )
        finally:
            server.stop()


def test_the_view_needs_only_the_infer_and_view_extras(proposal_run):
    """No JAX, MuJoCo or other extra's package (viser's own requirements aside) is imported."""
    import importlib.metadata
    import re

    from test_install_extras import BLOCKER, extras_only_imports

    needed = {"viser"} | {
        re.split(r"[<>=!~\[; ]", r, maxsplit=1)[0].lower()
        for r in importlib.metadata.requires("viser")
        if "extra ==" not in r
    }
    blocked = [name for name in extras_only_imports() if name.lower() not in needed]
    assert {"jax", "mujoco", "flax"} <= set(blocked)
    command = [sys.executable, "-c", BLOCKER, ",".join(blocked), "dgcmjax.commands.view"]
    with Served([*command, str(proposal_run), "--port", "0"]) as served:
        code = served.stop()
    assert code == 0
    assert "LOADED-BLOCKED \n" in "".join(served.lines)


def test_proposals_show_in_a_headless_browser(proposal_run, tmp_path):
    loaded = pv.load_proposal_view(proposal_run)
    centre = shapes.R_WORLD_CAMERA @ loaded.object_centroid
    look_at = centre + pv.CAMERA_LOOK_OFFSET
    expected = pixel_of(centre, look_at + pv.CAMERA_OFFSET, look_at)

    def magenta(image: np.ndarray) -> np.ndarray:
        rgb = image.astype(int)
        return (rgb[..., 0] > 180) & (rgb[..., 2] > 180) & (rgb[..., 1] < 120)

    command = [sys.executable, "-m", "dgcmjax.commands.view", str(proposal_run), "--port", "0"]
    with Served(command) as served:
        assert served.url.startswith("http://127.0.0.1:")
        image = screenshot(served.url, tmp_path, lambda im: magenta(im).sum() > 200)
        code = served.stop()
    assert code == 0  # Ctrl-C ends it cleanly
    assert image.shape[:2] == (WINDOW[1], WINDOW[0])
    assert not_background(image).mean() > 0.01  # not a blank canvas
    ys, xs = np.nonzero(magenta(image))
    assert len(xs) > 200, "the query's point cloud is not on the page"
    # It is where the initial camera sees the query object (a mug about 10 cm across).
    assert np.hypot(xs.mean() - expected[0], ys.mean() - expected[1]) < 60


# ------------------------------------------------------------------------------- trials


def test_a_trial_record_replays_at_its_grasp(trial_log):
    from robot.experiments.replay import (
        ReplayModel,
        moments,
        object_from_source,
        replayable,
        visible_geoms,
    )
    from robot.scene import SceneConfig

    log, _ = trial_log
    (record,) = [json.loads(line) for line in log.read_text().splitlines()]
    assert replayable([record]) == [record]
    assert moments(record)[0] == "rest" and moments(record)[-1] == "end"
    obj = object_from_source(record["object_source"], record["class_name"])
    assert obj.object_id == record["object_id"]
    replay = ReplayModel(obj)
    # At rest the object stands on the table: its lowest vertex at the table top.
    replay.pose(record["qpos"]["rest"])
    (object_geom,) = [g for g in replay.geoms if g.name == "object"]
    T = replay.geom_pose(object_geom.geom_id)
    lowest = (object_geom.vertices @ T[:3, :3].T + T[:3, 3])[:, 2].min()
    assert lowest == pytest.approx(SceneConfig().table_height, abs=0.005)
    if record["T_world_grasp"] is not None:
        # While the hand closes it is where the chosen grasp put it.
        replay.pose(record["qpos"]["close"])
        hand, grasp = replay.grasp_site_pose(), np.asarray(record["T_world_grasp"])
        assert np.linalg.norm(hand[:3, 3] - grasp[:3, 3]) < 0.015
        assert np.degrees(np.arccos(np.clip(hand[:3, 2] @ grasp[:3, 2], -1, 1))) < 10
    # The meshes are MuJoCo's geoms: their extents are the model's bounding boxes.
    model = replay.model
    shown = visible_geoms(model)
    assert {g.name for g in shown} >= {"object", "table_top", "base", "hand_l_finger_pad"}
    assert not any(g.name.startswith("object_collision") for g in shown)
    import mujoco

    for g in shown:
        if model.geom_type[g.geom_id] == mujoco.mjtGeom.mjGEOM_PLANE:
            continue
        centre, half = model.geom_aabb[g.geom_id][:3], model.geom_aabb[g.geom_id][3:]
        low, high = g.vertices.min(axis=0), g.vertices.max(axis=0)
        np.testing.assert_allclose((low + high) / 2, centre, atol=1e-6, err_msg=g.name)
        np.testing.assert_allclose((high - low) / 2, half, atol=1e-6, err_msg=g.name)


def test_the_replay_moves_the_scene_to_each_recorded_moment(trial_log):
    from dgcmjax.viewer.server import start_server
    from robot.experiments.replay import TrialReplay, moments

    log, _ = trial_log
    (record,) = [json.loads(line) for line in log.read_text().splitlines()]
    server = start_server("127.0.0.1", 0)
    try:
        replay = TrialReplay(server, [record])
        assert replay.current == (record["trial_id"], TrialReplay.default_moment(record))
        model = replay.model_for(record)
        (obj,) = [g.geom_id for g in model.geoms if g.name == "object"]
        for moment in moments(record):
            replay.move(moment)
            node = replay._geom_nodes[obj]
            model.pose(record["qpos"][moment])
            # (viser ignores a move of a few micrometres: the rest and move poses differ so)
            np.testing.assert_allclose(node.position, model.geom_pose(obj)[:3, 3], atol=1e-5)
        rest, end = record["qpos"]["rest"], record["qpos"]["end"]
        if record["success"]:  # lifted: the can rose between rest and end
            a = len(rest) - 7
            assert end[a + 2] > rest[a + 2] + 0.02
    finally:
        server.stop()


def test_records_without_replay_data_are_one_message(trial_log, tmp_path, capsys):
    from robot.evaluate import view_trials

    log, _ = trial_log
    row = json.loads(log.read_text().splitlines()[0])
    old = {k: v for k, v in row.items() if k not in ("qpos", "object_source")}
    (tmp_path / "old.jsonl").write_text(json.dumps(old) + "\n")
    assert view_trials(tmp_path / "old.jsonl", "127.0.0.1", 0) == 2
    captured = capsys.readouterr()
    assert "1 of 1 records" in captured.out and "predate replays" in captured.out
    assert f"error: no record in {tmp_path / 'old.jsonl'} can be replayed" in captured.err


@pytest.mark.slow  # about a minute: a trial run, then the browser
def test_a_trial_replays_in_a_headless_browser(trial_log, tmp_path):
    from robot.experiments.replay import CAMERA_ZOOM
    from robot.scene import SceneConfig

    log, args = trial_log
    (record,) = [json.loads(line) for line in log.read_text().splitlines()]
    config = SceneConfig()
    target = np.asarray(config.external_camera_target)
    position = target + CAMERA_ZOOM * (np.asarray(config.external_camera_pos) - target)
    # The view opens at the moment the hand closes: the can is where its free joint puts it.
    import mujoco

    from robot.experiments.replay import ReplayModel, object_from_source

    model = ReplayModel(object_from_source(record["object_source"], "can")).model
    joint = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "object_free")
    a = model.jnt_qposadr[joint]
    where = np.asarray(record["qpos"]["close" if "close" in record["qpos"] else "end"])[a : a + 3]
    expected = pixel_of(where, position, target)

    def blue(image: np.ndarray) -> np.ndarray:  # the object (rgba 0.2 0.45 0.8), shaded
        rgb = image.astype(int)
        return (rgb[..., 2] > rgb[..., 0] + 70) & (rgb[..., 2] > rgb[..., 1] + 40)

    def near(image: np.ndarray) -> np.ndarray:
        ys, xs = np.mgrid[: image.shape[0], : image.shape[1]]
        return np.hypot(xs - expected[0], ys - expected[1]) < 60

    command = [sys.executable, str(REPO / "evaluate.py"), *args, "--view", "--port", "0"]
    with Served(command) as served:  # the trial is recorded: it resumes straight to the view
        image = screenshot(served.url, tmp_path, lambda im: (blue(im) & near(im)).sum() > 50)
        code = served.stop()
    assert code == 0
    assert "heightmap" in "".join(served.lines)  # the success table was printed first
    assert not_background(image).mean() > 0.2  # floor, table and robot fill the page
    assert (blue(image) & near(image)).sum() > 50, "the can is not where the camera sees it"
