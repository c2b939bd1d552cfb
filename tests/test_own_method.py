"""A user's own grasp method in the trials: loading by path and by module, one error line for a
spec that loads nothing, every malformed answer a failed attempt with its reason, the example's
grasp frame against an analytic scene, the example's trials, and another gripper's convention
by round trip."""

import json
import sys

import numpy as np
import pytest
from conftest import REPO
from scipy.spatial.transform import Rotation

from render.camera import pixel_rays
from render.objects import make_procedural
from robot import evaluate
from robot.methods import make_method
from robot.observation import Observation
from robot.scene import Scene
from robot.segmentation import Segmentation
from robot.trial import run_trial
from robot.user_method import (
    PANDA_TIP_M,
    UserMethod,
    candidates_from,
    from_gripper,
    load_user_method,
    to_gripper,
)

SMOKE = REPO / "configs" / "trials" / "smoke.py"
EXAMPLE = REPO / "examples" / "own_method.py"
K = np.array([[538.391, 0, 315.307], [0, 538.085, 233.048], [0, 0, 1]])
ARGS = "depth, K, masks, T_world_camera, rng"


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(4, 4) T_world_camera of an OpenCV camera at ``eye`` looking at ``target`` (world z up),
    its x axis horizontal."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, eye
    return T


def rectangle_view(T_world_camera, centre, long_axis, half_sizes, height=480, width=640):
    """Depth (H, W) float32 and mask (H, W) of a horizontal rectangle at ``centre`` (world),
    ``half_sizes`` along ``long_axis`` and across it, by intersecting each pixel's ray with its
    plane."""
    rays = pixel_rays(K, height, width) @ T_world_camera[:3, :3].T  # world directions, z_cam = 1
    eye = T_world_camera[:3, 3]
    t = (centre[2] - eye[2]) / rays[..., 2]  # = camera-frame depth, the rays' z_cam being 1
    offset = eye + t[..., None] * rays - centre
    across = np.cross([0.0, 0.0, 1.0], long_axis)
    mask = (
        (t > 0)
        & (np.abs(offset @ long_axis) <= half_sizes[0])
        & (np.abs(offset @ across) <= half_sizes[1])
    )
    return np.where(mask, t, 0.0).astype(np.float32), mask


def synthetic_observation() -> Observation:
    """A 12 x 4 cm rectangle seen from 0.9 m, as a method would see it (no robot scene)."""
    T_world_camera = look_at(np.array([0.0, 0.0, 1.2]), np.array([0.6, 0.0, 0.5]))
    depth, mask = rectangle_view(
        T_world_camera, np.array([0.6, 0.0, 0.5]), np.array([1.0, 0.0, 0.0]), (0.06, 0.02)
    )
    points = (pixel_rays(K, *depth.shape) * depth[..., None])[mask]
    plane = np.array([0.0, -1.0, 0.0, 1.0])  # not read by the user's methods
    segmentation = Segmentation(mask, plane, points, 0, 1, len(points), (len(points),))
    return Observation(depth, K, segmentation, T_world_camera)


def method_answering(answer) -> UserMethod:
    def function(depth, K, masks, T_world_camera, rng):
        return answer() if callable(answer) else answer

    return UserMethod(function, "own_method")


def test_a_method_loads_by_path_and_by_module(tmp_path, monkeypatch):
    method = load_user_method(f"{EXAMPLE}:own_method")
    assert method.name == "own_method" and method.function.__name__ == "own_method"
    package = tmp_path / "my_grasps"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "fixed.py").write_text(
        "import numpy as np\n"
        "def propose(depth, K, masks, T_world_camera, rng):\n"
        "    T = np.eye(4)\n"
        "    T[:3, 3] = [0.01, 0.02, 0.9]\n"
        "    return [{'T_cam_grasp': T, 'width': 0.05, 'score': 2.0}]\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    observation = synthetic_observation()
    for spec in ("my_grasps.fixed:propose", str(package / "fixed.py") + ":propose"):
        for method in (load_user_method(spec), make_method(spec)):
            assert method.name == "propose"
            proposals = method.propose(observation, np.random.default_rng(0))
            assert proposals.failure is None and proposals.source == "propose"
            (candidate,) = proposals.candidates
            assert candidate.T_cam_grasp[:3, 3] == pytest.approx([0.01, 0.02, 0.9])
            assert candidate.width == 0.05 and candidate.score == 2.0


@pytest.mark.parametrize(
    "source, spec, message",
    [
        (None, "no/such/file.py:f", "no file no/such/file.py"),
        (None, "no_such_package_xyz.grasps:f", "no module no_such_package_xyz"),
        (None, f"{EXAMPLE}:not_there", "has no function not_there"),
        (None, "dgcn", "unknown method"),
        ("def f(depth, K):\n    return []\n", "f", f"must take the keyword arguments {ARGS}"),
        ("raise RuntimeError('no GPU')\n", "f", "raised RuntimeError: no GPU"),
        ("def heightmap(**kwargs):\n    return []\n", "heightmap", "built-in method's name"),
        ("f = 3\n", "f", "is not a function (int)"),
    ],
)
def test_a_spec_that_loads_no_method_is_one_error_line(tmp_path, capsys, source, spec, message):
    if source is not None:
        (tmp_path / "mine.py").write_text(source)
        spec = f"{tmp_path / 'mine.py'}:{spec}"
    out = tmp_path / "out"
    args = ["trials", "--config", str(SMOKE), "--method", spec, "--out", str(out)]
    assert evaluate.main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: --method {spec}: ") and message in err, err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert not out.exists()


def raises():
    return 1 / 0


NAN = np.eye(4)
NAN[0, 3] = np.nan
MIRRORED = np.diag([1.0, 1.0, -1.0, 1.0])


@pytest.mark.parametrize(
    "answer, reason, detail",
    [
        (raises, "method-error", "own_method raised ZeroDivisionError: division by zero"),
        (None, "no-proposal", "own_method returned None"),
        ([{"T_cam_grasp": NAN, "width": 0.05}], "bad-proposal", "grasp 0: NaN"),
        ([{"T_cam_grasp": np.eye(4), "width": np.nan}], "bad-proposal", "grasp 0: NaN"),
        ([{"T_cam_grasp": np.eye(3), "width": 0.05}], "bad-proposal", "shape (3, 3), not (4, 4)"),
        ([{"T_cam_grasp": MIRRORED, "width": 0.05}], "bad-proposal", "is not a rotation"),
        ([{"T_cam_grasp": 2 * np.eye(4), "width": 0.05}], "bad-proposal", "last row"),
        ([{"T_cam_grasp": np.eye(4), "width": 0.0}], "bad-proposal", "width 0.0 m is not positive"),
        ([{"T_cam_grasp": np.eye(4)}], "bad-proposal", "grasp 0: no 'width'"),
        ([{"T_cam_grasp": np.eye(4), "width": [0.05, 0.06]}], "bad-proposal", "single numbers"),
        ([{"T_world_grasp": np.eye(4), "width": 0.05}], "bad-proposal", "unknown key"),
        ([{"T_cam_grasp": "up", "width": 0.05}], "bad-proposal", "grasp 0: not numbers"),
        (np.eye(4), "bad-proposal", "returned a ndarray"),
        ([np.eye(4)], "bad-proposal", "grasp 0 is a ndarray, not a dict"),
        ({"T_cam_grasp": [np.eye(4)] * 2, "width": [0.05]}, "bad-proposal", "one entry a grasp"),
    ],
)
def test_every_malformed_answer_is_a_failure_with_its_reason(answer, reason, detail):
    proposals = method_answering(answer).propose(synthetic_observation(), None)
    assert proposals.candidates == [] and proposals.source == "own_method"
    assert proposals.failure[0] == reason and detail in proposals.failure[1], proposals.failure


def test_both_plain_forms_give_the_same_candidates_best_first():
    rng = np.random.default_rng(3)
    poses = np.stack([np.eye(4)] * 3)
    poses[:, :3, :3] = Rotation.random(3, random_state=rng).as_matrix()
    poses[:, :3, 3] = rng.normal(size=(3, 3))
    widths = [0.03, 0.05, 0.08]
    listed = candidates_from(
        [{"T_cam_grasp": p, "width": w} for p, w in zip(poses, widths, strict=True)], "k"
    )
    stacked = candidates_from({"T_cam_grasp": poses, "width": widths}, "k")
    for a, b, pose, w in zip(listed, stacked, poses, widths, strict=True):
        assert np.allclose(a.T_cam_grasp, pose) and np.allclose(b.T_cam_grasp, pose)
        assert a.width == b.width == w and a.kind == b.kind == "k"
    assert [c.score for c in listed] == [3.0, 2.0, 1.0]  # the order ranks them
    # float32 rounding of a rotation is accepted and the rotation made exact.
    (rounded,) = candidates_from([{"T_cam_grasp": poses[0].astype(np.float32), "width": 0.03}], "")
    R = rounded.T_cam_grasp[:3, :3]
    assert np.abs(R.T @ R - np.eye(3)).max() < 1e-12 and np.linalg.det(R) == pytest.approx(1.0)
    assert np.abs(R - poses[0][:3, :3]).max() < 1e-6


def test_the_examples_grasp_frame_against_an_analytic_rectangle():
    """A 12 x 4 cm horizontal rectangle turned 0.5 rad about world z, seen obliquely from
    0.9 m: the grasp approaches along world -z, closes across the long side (perpendicular to
    it, horizontal), opens 4 cm + the 1 cm margin, and is centred on the rectangle."""
    T_world_camera = look_at(np.array([0.05, -0.1, 1.2]), np.array([0.6, 0.05, 0.45]))
    centre = np.array([0.62, 0.03, 0.55])
    long_axis = np.array([np.cos(0.5), np.sin(0.5), 0.0])
    depth, mask = rectangle_view(T_world_camera, centre, long_axis, (0.06, 0.02))
    assert mask.sum() > 1000
    method = load_user_method(f"{EXAMPLE}:own_method")
    example = sys.modules[method.function.__module__]
    proposals = method.propose_scene(depth, K, [mask], T_world_camera, np.random.default_rng(0))
    (grasp,) = proposals.candidates
    R_world_camera = T_world_camera[:3, :3]
    assert np.allclose(grasp.T_cam_grasp[:3, 2], R_world_camera.T @ [0.0, 0.0, -1.0], atol=1e-9)
    T_world_grasp = T_world_camera @ grasp.T_cam_grasp
    closing = T_world_grasp[:3, 0]
    assert abs(closing[2]) < 1e-9
    # A pixel's footprint here is about 2-3 mm: the rectangle's sampled edges lie within one.
    assert abs(closing @ long_axis) < 0.02  # within about a degree of perpendicular
    assert grasp.width == pytest.approx(0.04 + example.MARGIN_M, abs=0.006)
    assert T_world_grasp[:2, 3] == pytest.approx(centre[:2], abs=0.003)
    assert T_world_grasp[2, 3] == pytest.approx(centre[2] + example.LOW_CLEARANCE_M, abs=1e-5)


def test_the_example_grasps_a_box_in_the_trials(tmp_path, capsys):
    """Two smoke trials of the example on a box (flat sides: an easy top grasp); the records,
    the summary and the table name the method by its function."""
    out, summary = tmp_path / "trials", tmp_path / "own.json"
    spec = f"{EXAMPLE}:own_method"
    args = ["trials", "--config", str(SMOKE), "--method", spec, "--objects", "box"]
    args += ["--out", str(out), "--json", str(summary), "--config.poses_per_object=2"]
    assert evaluate.main(args) == 0
    table = capsys.readouterr().out
    assert "\nown_method " in table
    result = json.loads(summary.read_text())
    assert result["method"] == "own_method" and result["trials"] == 2
    rows = [json.loads(line) for line in (out / "trials-own_method.jsonl").read_text().splitlines()]
    assert len(rows) == 2 and {row["method"] for row in rows} == {"own_method"}
    assert {row["proposer"] for row in rows} == {"own_method"}
    successes = [row for row in rows if row["success"]]
    assert successes, [(row["reason"], row["detail"]) for row in rows]
    for row in successes:  # physics decided: fingers apart on the box, the box lifted
        assert row["finger_gap_m"] > 0.004 and row["lifted_m"] > 0.02
    assert result["success"]["box"] == pytest.approx(len(successes) / len(rows))


@pytest.fixture(scope="module")
def can_scene():
    scene = Scene(make_procedural("can", 5, seed=0))
    yield scene
    scene.close()


@pytest.mark.parametrize(
    "answer, reason, detail",
    [
        (raises, "method-error", "ZeroDivisionError"),
        ([{"T_cam_grasp": NAN, "width": 0.05}], "bad-proposal", "NaN"),
        ([{"T_cam_grasp": np.ones(5), "width": 0.05}], "bad-proposal", "shape (5,)"),
        ([], "no-proposal", "own_method proposed nothing"),
    ],
)
def test_a_failing_method_is_a_recorded_failed_trial(can_scene, answer, reason, detail):
    record = run_trial(can_scene, method_answering(answer), "can-005/0", 0, 3)
    assert not record.success and record.method == record.proposer == "own_method"
    assert record.reason == reason and detail in record.detail, (record.reason, record.detail)
    assert record.candidates == 0 and record.tried == 0 and "propose" in record.seconds


@pytest.mark.parametrize("approach, closing", [(2, 0), (0, 1), (1, 2), (2, 1), (0, 2)])
def test_another_grippers_convention_round_trips(approach, closing):
    rng = np.random.default_rng(approach * 3 + closing)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.normal(size=3)
    other = to_gripper(T, approach, closing, 0.08)
    assert np.allclose(from_gripper(other, approach, closing, 0.08), T, atol=1e-12)
    assert np.allclose(
        to_gripper(from_gripper(other, approach, closing, 0.08), approach, closing, 0.08),
        other,
        atol=1e-12,
    )
    assert np.linalg.det(other[:3, :3]) == pytest.approx(1.0)
    assert np.allclose(other[:3, approach], T[:3, 2]) and np.allclose(other[:3, closing], T[:3, 0])


def test_a_panda_grasp_becomes_a_grasp_between_its_fingertips():
    """A Franka Panda hand frame (approach z, closing x, fingertips 0.1034 m out): the grasp's
    origin is the point between the Panda's fingertips, its axes the Panda's."""
    panda = np.eye(4)
    panda[:3, :3] = Rotation.from_euler("xyz", [2.5, 0.3, -1.0]).as_matrix()
    panda[:3, 3] = [0.1, -0.05, 0.8]
    T = from_gripper(panda)
    assert T[:3, 3] == pytest.approx((panda @ [0.0, 0.0, PANDA_TIP_M, 1.0])[:3])
    assert np.allclose(T[:3, :3], panda[:3, :3])  # the same axes: approach z, closing x
    (candidate,) = candidates_from([{"T_cam_grasp": T, "width": 0.06}], "panda")
    assert np.allclose(candidate.T_cam_grasp, T)
