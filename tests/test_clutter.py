"""The clutter-removal benchmark: scenes, all-cluster segmentation, episodes, metrics, resume.

Scenes hold few objects here (2-3) so each test takes seconds; everything is decided by physics.
"""

from __future__ import annotations

import json
import math

import mujoco
import numpy as np
import pytest

from render.objects import make_procedural
from render.preprocess import PreprocessError
from robot.clutter import benchmark
from robot.clutter.episode import Attempt, EpisodeRecord, episode_end, run_attempts, run_episode
from robot.clutter.layout import footprint, in_area, lay_out, upright_deg
from robot.clutter.metrics import clutter_table, occlusion_table
from robot.clutter.perception import segment_scene
from robot.clutter.scene import ClutterScene
from robot.methods import make_method
from robot.observation import Proposals
from robot.segmentation import segment_clusters
from robot.trial import observe


@pytest.fixture(scope="module")
def objects():
    return [
        make_procedural("can", 6, 0),
        make_procedural("box", 5, 0),
        make_procedural("cup", 5, 0),
    ]


@pytest.fixture(scope="module")
def scene(objects):
    with ClutterScene(objects, "pile", arrange=lay_out) as s:
        yield s


def _poses(scene: ClutterScene) -> np.ndarray:
    return np.array([scene.object_pose(k) for k in range(len(scene.objects))])


def _object_contacts(scene: ClutterScene) -> list[tuple[int, int, float]]:
    """(object a, object b, distance) of every contact between two objects."""
    owner = {int(g): k for k, geoms in enumerate(scene.geoms) for g in geoms}
    out = []
    for i in range(scene.data.ncon):
        c = scene.data.contact[i]
        a, b = owner.get(int(c.geom[0])), owner.get(int(c.geom[1]))
        if a is not None and b is not None and a != b:
            out.append((a, b, float(c.dist)))
    return out


def _place_upright(scene: ClutterScene, placements: dict[int, tuple[float, float]]) -> None:
    """Stand the objects of ``placements`` (index -> (dx, dy) from the table centre) upright,
    park the others, and let them settle."""
    scene.clear()
    for k, (dx, dy) in placements.items():
        T = np.eye(4)
        T[:2, 3] = scene.config.table_center[:2] + (dx, dy)
        T[2, 3] = scene.table_top_z + 0.002 - scene.hulls[k][:, 2].min()
        scene.place(k, T)
    assert scene.settle()


def test_scenes_are_the_same_for_a_seed_and_differ_between_seeds(objects, scene):
    pool = [make_procedural(c, i, 0) for c in ("can", "mug", "box") for i in (5, 6)]
    a = benchmark.scene_objects(pool, 3, seed=0, index=4)
    assert [o.object_id for o in a] == [o.object_id for o in benchmark.scene_objects(pool, 3, 0, 4)]
    assert len({o.object_id for o in a}) == 3
    draws = {tuple(o.object_id for o in benchmark.scene_objects(pool, 3, 0, i)) for i in range(6)}
    assert len(draws) > 1
    for kind in ("pile", "packed"):
        scene.kind = kind
        scene.reset(11)
        first = _poses(scene)
        with ClutterScene(
            objects, kind, arrange=lay_out
        ) as other:  # another process, another method: same
            other.reset(11)
            np.testing.assert_allclose(_poses(other), first, atol=1e-9)
        scene.reset(12)
        assert np.abs(_poses(scene)[:, :3, 3] - first[:, :3, 3]).max() > 0.01


def test_packed_objects_stand_upright_and_apart(scene):
    scene.kind = "packed"
    for seed in (0, 1):
        scene.reset(seed)
        for k in range(len(scene.objects)):
            assert upright_deg(scene.object_pose(k)) < 10.0
            assert in_area(scene, k) and scene.on_table(k)
            assert abs(scene.object_height_above_table(k)) < 0.003  # on the table, not on another
        shapes = []
        for k in range(len(scene.objects)):
            T = scene.object_pose(k)
            yaw = math.atan2(T[1, 0], T[0, 0])
            from shapely.affinity import rotate, translate

            shapes.append(translate(rotate(footprint(scene, k), yaw, (0, 0), True), *T[:2, 3]))
        for i in range(len(shapes)):
            for j in range(i):
                assert shapes[i].distance(shapes[j]) > 0.0
        mujoco.mj_forward(scene.model, scene.data)
        assert not [c for c in _object_contacts(scene) if c[2] < 0.0]


def test_pile_objects_lie_within_the_area_on_the_table(scene):
    scene.kind = "pile"
    half = 0.5 * np.asarray(scene.area)
    for seed in (0, 1):
        scene.reset(seed)
        assert scene.in_scene.all()
        for k in range(len(scene.objects)):
            offset = scene.object_pose(k)[:2, 3] - scene.config.table_center[:2]
            assert np.all(np.abs(offset) <= half)
            assert scene.object_height_above_table(k) > -0.005  # on the table top or above it
        # the pile has settled: nothing moves
        before = _poses(scene)
        scene.step(100)
        assert np.abs(_poses(scene)[:, :3, 3] - before[:, :3, 3]).max() < 1e-3


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_clusters_separate_apart_objects_and_merge_touching_ones(scene):
    # can (r 5.1 cm) and cup (r 3.3 cm) 20 cm apart: two clusters, each one object's mask.
    _place_upright(scene, {0: (0.0, -0.1), 2: (0.0, 0.1)})
    depth = scene.head_depth()
    instances = segment_scene(scene, depth, "simulator", rng_seed=0)
    clusters = segment_clusters(depth, scene.K)
    assert len(instances) == 2 and len(clusters) == 2
    for cluster in clusters:
        assert max(_iou(cluster.mask, inst.mask) for inst in instances) > 0.9
    # side by side, touching (centres 5.1 + 3.3 cm apart): one cluster holding both.
    _place_upright(scene, {0: (0.0, -0.02), 2: (0.0, 0.064)})
    mujoco.mj_forward(scene.model, scene.data)
    assert any(c[2] < 0.002 for c in _object_contacts(scene))
    depth = scene.head_depth()
    instances = segment_scene(scene, depth, "simulator", rng_seed=0)
    clusters = segment_clusters(depth, scene.K)
    assert len(instances) == 2 and len(clusters) == 1
    both = instances[0].mask | instances[1].mask
    assert _iou(clusters[0].mask, both) > 0.9


def test_a_removed_object_is_out_of_the_scene(scene):
    _place_upright(scene, {0: (0.0, -0.1), 1: (0.0, 0.1)})
    assert set(scene.object_geoms) == set(scene.geoms[0]) | set(scene.geoms[1])
    scene.remove(1)
    assert not scene.in_scene[1] and [k for k, _ in scene.object_sets()] == [0]
    assert not set(scene.object_geoms) & set(scene.geoms[1])
    assert not (scene.instance_masks() == 1).any()
    assert len(segment_clusters(scene.head_depth(), scene.K)) == 1
    assert not scene.on_table(1)
    assert scene.settle()  # parked at rest, far from the table
    assert np.linalg.norm(scene.object_pose(1)[:2, 3] - scene.config.table_center[:2]) > 3.0


def _scripted(outcomes: list[bool], objects: int) -> tuple[list[Attempt], str]:
    left = [objects]

    def attempt(k: int) -> Attempt:
        left[0] -= outcomes[k]
        return Attempt(k, success=outcomes[k], reason="success" if outcomes[k] else "missed")

    return run_attempts(objects, attempt, lambda: left[0])


def test_an_episode_ends_when_clear_after_two_failures_or_after_n_plus_two_attempts():
    attempts, end = _scripted([True, True, True], 3)
    assert (len(attempts), end) == (3, "clear")
    attempts, end = _scripted([True, False, False, True], 3)
    assert (len(attempts), end) == (3, "failures")
    attempts, end = _scripted([False, True, False, True, False, True, True], 3)
    assert (len(attempts), end) == (5, "attempts")
    attempts, end = _scripted([False, True, False, True, True], 3)
    assert (len(attempts), end) == (5, "clear")
    assert episode_end([], 0, 3) == "clear"
    assert episode_end([False], 2, 3) is None


class ProposesNothing:
    name = "nothing"

    def propose(self, observation, rng) -> Proposals:
        return Proposals([], source="nothing")


def test_a_method_that_proposes_nothing_fails_twice_and_ends_the_episode(objects, scene):
    scene.kind = "packed"
    record = EpisodeRecord("packed/0", "nothing", "packed", 0, 3, "depth", [], [])
    run_episode(scene, ProposesNothing(), record)
    assert record.ended == "failures" and len(record.attempts) == 2
    assert all(a["reason"] == "no-proposal" and a["clusters"] >= 1 for a in record.attempts)
    assert record.removed == [] and scene.in_scene.all()


class TooSparse(ProposesNothing):
    def propose(self, observation, rng) -> Proposals:
        raise PreprocessError("only 12 object pixels with valid depth in the crop")


def test_a_cluster_too_sparse_for_the_method_is_passed_over_not_an_error(scene):
    scene.kind = "packed"
    record = EpisodeRecord("packed/0", "sparse", "packed", 0, 3, "depth", [], [])
    run_episode(scene, TooSparse(), record)
    assert [a["reason"] for a in record.attempts] == ["no-proposal", "no-proposal"]


def _record(kind: str, objects: int, outcomes: list[bool], removed: int) -> dict:
    attempts = [{"success": s, "reason": "success" if s else "missed"} for s in outcomes]
    return {
        "kind": kind,
        "objects": [f"o{k}" for k in range(objects)],
        "removed": [f"o{k}" for k in range(removed)],
        "fell": [],
        "ended": "clear" if removed == objects else "failures",
        "attempts": attempts,
    }


def test_gsr_and_dr_are_counted_over_attempts_and_objects():
    rows = [_record("pile", 3, [True, False, True, True], 3), _record("pile", 2, [False, False], 0)]
    unlaid = _record("pile", 4, [], 0) | {"ended": "error"}  # no layout held: counted apart
    table = clutter_table([*rows, unlaid])
    assert table["not_laid_out"] == 1
    assert table["gsr"] == pytest.approx(3 / 6) and table["dr"] == pytest.approx(3 / 5)
    assert (table["scenes"], table["attempts"], table["removed"]) == (2, 6, 3)
    assert table["ends"] == {"clear": 1, "failures": 1} and table["failures"] == {"missed": 3}
    assert clutter_table([])["gsr"] == 0.0
    rows[0]["attempts"][0] |= {"nearest_distance": 0.6, "target": "o1"}
    rows[0]["attempts"][1] |= {"nearest_distance": 0.9, "target": "o2"}
    occlusion = occlusion_table(rows, {"o1": 0.3, "o2": 0.6})
    assert occlusion["ratio_median"] == pytest.approx(1.75) and occlusion["gsr"] == 0.5


def test_the_command_resumes_without_redoing_finished_scenes(tmp_path, monkeypatch, capsys):
    from robot import evaluate

    monkeypatch.setattr(benchmark, "make_method", lambda *args: ProposesNothing())
    ran: list[str] = []
    real = benchmark.run_episode

    def counting(scene, method, record, **kwargs):
        ran.append(record.trial_id)
        if len(ran) == 2 and interrupt:
            raise KeyboardInterrupt
        return real(scene, method, record, **kwargs)

    monkeypatch.setattr(benchmark, "run_episode", counting)
    argv = [
        "clutter",
        "--config",
        "configs/trials/clutter.py",
        "--method",
        "antipodal",
        "--objects",
        "can,cup",
        "--out",
        str(tmp_path / "out"),
        "--json",
        str(tmp_path / "summary.json"),
        "--config.scenes=1",
        "--config.objects_per_scene=2",
        "--config.target_instances=(5,)",
    ]
    interrupt = True
    with pytest.raises(KeyboardInterrupt):
        evaluate.main(argv)
    assert ran == ["pile/0", "packed/0"]
    interrupt = False
    assert evaluate.main(argv) == 0
    assert ran == ["pile/0", "packed/0", "packed/0"]  # pile/0 was not run again
    summary = json.loads((tmp_path / "summary.json").read_text())
    for kind in ("pile", "packed"):
        assert summary[kind]["scenes"] == 1 and summary[kind]["attempts"] == 2
        assert summary[kind]["gsr"] == 0.0 and summary[kind]["dr"] == 0.0
    assert "packed" in capsys.readouterr().out
    assert evaluate.main(argv) == 0 and len(ran) == 3  # all done: nothing runs


def test_a_bad_clutter_config_stops_the_command_with_one_line(tmp_path, capsys):
    from robot import evaluate

    code = evaluate.main(
        ["clutter", "--method", "antipodal", "--out", str(tmp_path), "--config.kinds=heap"]
    )
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "kinds" in err and "pile" in err


def test_antipodal_removes_an_object_of_an_easy_scene(objects, scene):
    scene.kind = "packed"
    record = EpisodeRecord("packed/0", "antipodal", "packed", 0, 5, "depth", [], [])
    run_episode(scene, make_method("antipodal"), record)
    assert record.removed, record.attempts
    for name in record.removed:
        k = [o.object_id for o in objects].index(name)
        assert not scene.in_scene[k] and not scene.on_table(k)
    assert sum(a["success"] for a in record.attempts) == len(record.removed)
    assert record.ended in ("clear", "failures", "attempts")
    assert int(scene.in_scene.sum()) + len(record.removed) + len(record.fell) == len(objects)
    depth = observe(scene, None)  # what is left is what the camera sees
    assert len(segment_scene(scene, depth, "simulator", 0)) <= int(scene.in_scene.sum())
