"""The proposal pipeline end to end: database on disk, the propose CLI, bad input."""

import json

import numpy as np
import pytest
from conftest import BUNDLED_MODEL
from PIL import Image

from dgcmjax.commands import propose
from dgcmjax.experience.clustering import cluster_grasps, grasp_error
from dgcmjax.experience.database import ExperienceDB
from dgcmjax.experience.offline import annotation_grasp, render_views
from dgcmjax.experience.proposer import GraspProposer, MemoryExperiences, refit_widths
from dgcmjax.experience.transfer import GraspProposal
from dgcmjax.network.loading import load_model, model_fingerprint
from render.camera import HSR_HEAD
from render.objects import GRASP_MARGIN, make_procedural


@pytest.fixture(scope="module")
def views():
    objects = [make_procedural(name, 5, seed=0) for name in ("can", "mug")]
    return render_views(objects, views=3, seed=4)


@pytest.fixture(scope="module")
def database(tmp_path_factory, views):
    model = load_model(BUNDLED_MODEL)
    directory = tmp_path_factory.mktemp("db") / "experiences"
    db = ExperienceDB.create(
        directory,
        model_fingerprint(BUNDLED_MODEL),
        model.config.descriptor_dim,
        model.config.crop_size,
    )
    for per_object in views:
        v = per_object[0]
        db.add_group(v.experience_group(model))
    db.close()
    return directory


def test_database_and_memory_store_propose_the_same_grasps(database, views):
    model = load_model(BUNDLED_MODEL)
    memory = MemoryExperiences()
    with ExperienceDB.open(database, model_fingerprint(BUNDLED_MODEL)) as db:
        rows = db.get_many([i for i in range(1, len(db) + 1)])
        for group in sorted({r.group for r in rows}):
            memory.add_group([r for r in rows if r.group == group])
        v = views[1][1]  # another view of the mug
        on_disk = GraspProposer(model, db).propose(v.depth, v.mask, HSR_HEAD.K)
    in_memory = GraspProposer(model, memory).propose(v.depth, v.mask, HSR_HEAD.K)
    assert on_disk.best is not None and in_memory.best is not None
    np.testing.assert_allclose(on_disk.best.T_cam_grasp, in_memory.best.T_cam_grasp, atol=1e-9)
    assert on_disk.experiences[0].class_name == "mug"
    dt, dr = grasp_error(on_disk.best.T_cam_grasp, v.T_cam_grasp)
    assert dt < 0.05 and dr < 15


def test_propose_cli_writes_grasps_and_a_picture(tmp_path, database, views):
    v = views[0][2]  # a new view of the can
    depth_mm = np.round(v.depth * 1000).astype(np.uint16)
    Image.fromarray(depth_mm).save(tmp_path / "depth.png")
    np.save(tmp_path / "mask.npy", v.mask)
    K = HSR_HEAD
    code = propose.main(
        [
            "--model",
            str(BUNDLED_MODEL),
            "--db",
            str(database),
            "--depth",
            str(tmp_path / "depth.png"),
            "--mask",
            str(tmp_path / "mask.npy"),
            "--intrinsics",
            f"{K.fx},{K.fy},{K.cx},{K.cy}",
            "--json",
            str(tmp_path / "out.json"),
            "--png",
            str(tmp_path / "out.png"),
        ]
    )
    assert code == 0
    out = json.loads((tmp_path / "out.json").read_text())
    best = np.array(out["grasps"][0]["T_cam_grasp"])
    assert out["nearest"][0]["class_name"] == "can"
    dt, dr = grasp_error(best, v.T_cam_grasp)
    assert dt < 0.05 and dr < 15
    assert set(out["timings_ms"]) >= {"preprocess", "encode", "retrieve", "decode", "transfer"}
    picture = Image.open(tmp_path / "out.png")
    assert picture.size[0] > 3 * 192 and picture.size[1] > 2 * 192


def test_propose_cli_errors_name_the_problem(tmp_path, database, views, capsys):
    v = views[0][0]
    np.save(tmp_path / "depth.npy", v.depth)
    np.save(tmp_path / "empty.npy", np.zeros_like(v.mask))
    np.save(tmp_path / "small.npy", np.zeros((10, 10), bool))
    common = [
        "--model",
        str(BUNDLED_MODEL),
        "--db",
        str(database),
        "--json",
        str(tmp_path / "o.json"),
    ]
    cases = [
        (
            [
                "--depth",
                str(tmp_path / "depth.npy"),
                "--mask",
                str(tmp_path / "empty.npy"),
                "--intrinsics",
                "538,538,315,233",
            ],
            "mask is empty",
        ),
        (
            [
                "--depth",
                str(tmp_path / "depth.npy"),
                "--mask",
                str(tmp_path / "small.npy"),
                "--intrinsics",
                "538,538,315,233",
            ],
            "does not match depth shape",
        ),
        (
            [
                "--depth",
                str(tmp_path / "nope.png"),
                "--mask",
                str(tmp_path / "small.npy"),
                "--intrinsics",
                "538,538,315,233",
            ],
            "does not exist",
        ),
        (
            [
                "--depth",
                str(tmp_path / "depth.npy"),
                "--mask",
                str(tmp_path / "empty.npy"),
                "--intrinsics",
                "538,538",
            ],
            "fx,fy,cx,cy",
        ),
    ]
    for extra, message in cases:
        assert propose.main(common + extra) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "o.json").exists()


GOOD_K = f"{HSR_HEAD.fx},{HSR_HEAD.fy},{HSR_HEAD.cx},{HSR_HEAD.cy}"


@pytest.mark.parametrize(
    ("depth_file", "intrinsics", "extra", "message"),
    [
        ("depth.npy", "538.391,538.085,31530,23304", [], "principal point (31530, 23304) px lies"),
        ("depth.npy", "538.391,538.085,-5,233", [], "cx must be within 0-640 and cy within 0-480"),
        ("depth.npy", "10,10,0,0", [], "m from the camera, beyond a depth camera's 10.0 m"),
        ("bool.npy", GOOD_K, [], "holds booleans (is it a mask?)"),
        ("complex.npy", GOOD_K, [], "holds complex numbers (complex64)"),
        ("huge.png", GOOD_K, [], "16000 x 16000 pixels, more than the"),
        ("depth.npy", GOOD_K, ["-k", "-3"], "-k must be at least 1 (experiences), got -3"),
        ("depth.npy", GOOD_K, ["-k", "0"], "-k must be at least 1"),
    ],
)
def test_impossible_cameras_and_depths_are_refused_in_one_line(
    tmp_path, database, views, capsys, depth_file, intrinsics, extra, message
):
    """Each of these gave a grasp (or a traceback) and now is one line
    ``error: ...`` naming the input and what is valid, exit 2, nothing written. A principal point
    far outside the 640 x 480 image put the best grasp 78 m to the side; a principal point at
    the image's corner with a 10 px focal length puts the object ~40 m away; a boolean array
    (the mask passed as depth) was read as 1 m; complex depth only warned; a 16000 x 16000 PNG
    raised PIL's DecompressionBombError; ``-k -3`` a ValueError, ``-k 0`` was accepted."""
    v = views[0][2]
    files = {
        "depth.npy": lambda path: np.save(path, v.depth),
        "bool.npy": lambda path: np.save(path, v.mask),
        "complex.npy": lambda path: np.save(path, v.depth.astype(np.complex64)),
        "huge.png": lambda path: Image.new("1", (16000, 16000)).save(path),  # 31 kB, 256 Mpx
    }
    files[depth_file](tmp_path / depth_file)
    np.save(tmp_path / "mask.npy", v.mask)
    out = tmp_path / "o.json"
    args = ["--model", str(BUNDLED_MODEL), "--db", str(database), "--json", str(out)]
    args += ["--mask", str(tmp_path / "mask.npy"), "--depth", str(tmp_path / depth_file)]
    assert propose.main([*args, "--intrinsics", intrinsics, *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1, err
    assert message in err and "Traceback" not in err, err
    assert not out.exists()


def test_the_refused_view_with_its_own_camera_is_proposed_near_the_camera(
    tmp_path, database, views
):
    """The view the test above refuses, with its own intrinsics: every grasp by the object."""
    v = views[0][2]
    np.save(tmp_path / "depth.npy", v.depth)
    np.save(tmp_path / "mask.npy", v.mask)
    out = tmp_path / "o.json"
    args = ["--model", str(BUNDLED_MODEL), "--db", str(database), "--json", str(out)]
    args += ["--mask", str(tmp_path / "mask.npy"), "--depth", str(tmp_path / "depth.npy")]
    assert propose.main([*args, "--intrinsics", GOOD_K, "-k", "1"]) == 0
    grasps = json.loads(out.read_text())["grasps"]
    assert grasps and all(np.linalg.norm(np.array(g["T_cam_grasp"])[:3, 3]) < 3 for g in grasps)


def test_a_transferred_grasp_beyond_the_cameras_range_is_no_proposal(database, views, monkeypatch):
    """Whatever the transfer returns, a grasp farther from the camera than a depth camera sees
    (10 m) is a failure ('too-far'), never a proposal: here the transfer is made to put every
    grasp 50 m away."""
    import dataclasses

    from dgcmjax.experience import proposer as proposer_module

    transfer = proposer_module.transfer_grasp

    def far_away(*args, **kwargs):
        out = transfer(*args, **kwargs)
        if isinstance(out, GraspProposal):
            T = out.T_cam_grasp.copy()
            T[:3, 3] += [50.0, 0.0, 0.0]
            out = dataclasses.replace(out, T_cam_grasp=T)
        return out

    model = load_model(BUNDLED_MODEL)
    v = views[0][2]
    with ExperienceDB.open(database, model_fingerprint(BUNDLED_MODEL)) as db:
        near = GraspProposer(model, db).propose(v.depth, v.mask, HSR_HEAD.K)
        monkeypatch.setattr(proposer_module, "transfer_grasp", far_away)
        far = GraspProposer(model, db).propose(v.depth, v.mask, HSR_HEAD.K)
    assert near.proposals and near.best is not None
    assert far.proposals == [] and far.best is None
    assert [f.reason for f in far.failures].count("too-far") == len(near.proposals)


def test_float_millimetres_are_refused_by_propose_and_remember(tmp_path, database, views, capsys):
    """A float depth image in millimetres (the object 1 km away if read as metres) is an error
    naming the units and the fix; nothing is proposed or stored. The same depth in uint16
    millimetres is legal and proposes the grasp."""
    from dgcmjax.commands import remember

    v = views[0][2]
    np.save(tmp_path / "mm.npy", (v.depth * 1000).astype(np.float32))
    np.save(tmp_path / "mm16.npy", np.round(v.depth * 1000).astype(np.uint16))
    np.save(tmp_path / "mask.npy", v.mask)
    (tmp_path / "grasp.json").write_text(
        json.dumps({"T_cam_grasp": v.T_cam_grasp.tolist(), "width": v.width})
    )
    K = HSR_HEAD
    common = ["--model", str(BUNDLED_MODEL), "--mask", str(tmp_path / "mask.npy")]
    common += ["--intrinsics", f"{K.fx},{K.fy},{K.cx},{K.cy}"]
    out = str(tmp_path / "o.json")
    assert (
        propose.main(
            [*common, "--db", str(database), "--depth", str(tmp_path / "mm.npy"), "--json", out]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "looks like millimetres: pass metres (depth / 1000) or uint16 millimetres" in err
    assert not (tmp_path / "o.json").exists()
    db = tmp_path / "new-db"
    args = [*common, "--db", str(db), "--depth", str(tmp_path / "mm.npy")]
    assert remember.main([*args, "--grasp", str(tmp_path / "grasp.json")]) == 2
    assert "looks like millimetres" in capsys.readouterr().err and not db.exists()
    assert (
        propose.main(
            [*common, "--db", str(database), "--depth", str(tmp_path / "mm16.npy"), "--json", out]
        )
        == 0
    )
    best = np.array(json.loads((tmp_path / "o.json").read_text())["grasps"][0]["T_cam_grasp"])
    assert grasp_error(best, v.T_cam_grasp)[0] < 0.05


def test_a_full_disk_while_writing_the_picture_is_one_message_and_leaves_no_temporary(
    tmp_path, database, views, capsys, monkeypatch
):
    """propose --png on a full disk: exit 2 with one line naming the file and
    the disk, no traceback, no ``*.tmp-*`` left; the JSON written before it is whole."""
    import errno
    import os

    v = views[0][1]
    np.save(tmp_path / "depth.npy", v.depth)
    np.save(tmp_path / "mask.npy", v.mask)
    fsync = os.fsync

    def full_for_pictures(fd: int) -> None:
        if ".png" in os.readlink(f"/proc/self/fd/{fd}"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        fsync(fd)

    monkeypatch.setattr(os, "fsync", full_for_pictures)
    K = HSR_HEAD
    args = ["--model", str(BUNDLED_MODEL), "--db", str(database)]
    args += ["--depth", str(tmp_path / "depth.npy"), "--mask", str(tmp_path / "mask.npy")]
    args += ["--intrinsics", f"{K.fx},{K.fy},{K.cx},{K.cy}"]
    args += ["--json", str(tmp_path / "out.json"), "--png", str(tmp_path / "out.png")]
    assert propose.main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: cannot write {tmp_path / 'out.png'}") and err.count("\n") == 1
    assert f"the disk holding {tmp_path} is full" in err and "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["depth.npy", "mask.npy", "out.json"]
    assert json.loads((tmp_path / "out.json").read_text())["grasps"]


def test_top_grasp_is_the_across_body_one():
    mug = make_procedural("mug", 0, seed=3)
    grasp = annotation_grasp(mug)
    assert grasp.kind == "top" and grasp.width > 0.05  # not the rim pinch


def test_remember_then_propose_from_the_command_line(tmp_path, views, capsys):
    from dgcmjax.commands import remember

    stored, query = views[1][0], views[1][2]  # two views of the mug
    np.save(tmp_path / "depth.npy", stored.depth)
    np.save(tmp_path / "mask.npy", stored.mask)
    grasp = {"T_cam_grasp": stored.T_cam_grasp.tolist(), "width": stored.width}
    (tmp_path / "grasp.json").write_text(json.dumps(grasp))
    db = tmp_path / "db"
    K = HSR_HEAD
    intrinsics = f"{K.fx},{K.fy},{K.cx},{K.cy}"
    args = [
        "--model",
        str(BUNDLED_MODEL),
        "--db",
        str(db),
        "--depth",
        str(tmp_path / "depth.npy"),
        "--mask",
        str(tmp_path / "mask.npy"),
        "--intrinsics",
        intrinsics,
    ]
    assert (
        remember.main([*args, "--grasp", str(tmp_path / "grasp.json"), "--class-name", "mug"]) == 0
    )
    (tmp_path / "bad.json").write_text('{"width": 0.05}')
    assert remember.main([*args, "--grasp", str(tmp_path / "bad.json")]) == 2
    assert "T_cam_grasp" in capsys.readouterr().err
    # Grasps that could never be proposed: off the object, wider than the hand.
    away = stored.T_cam_grasp.copy()
    away[:3, 3] += [0.0, 0.0, 0.5]
    for T, width, message in [
        (away, stored.width, "could never be proposed"),
        (stored.T_cam_grasp, 0.2, "0 < width <= 0.135"),
    ]:
        (tmp_path / "bad.json").write_text(json.dumps({"T_cam_grasp": T.tolist(), "width": width}))
        assert remember.main([*args, "--grasp", str(tmp_path / "bad.json")]) == 2
        err = capsys.readouterr().err
        assert message in err and "nothing was stored" in err and "Traceback" not in err
    with ExperienceDB.open(db) as opened:
        assert len(opened) == 5 and opened.get(1).class_name == "mug"
    np.save(tmp_path / "depth.npy", query.depth)
    np.save(tmp_path / "mask.npy", query.mask)
    assert propose.main([*args, "--json", str(tmp_path / "out.json")]) == 0
    best = np.array(json.loads((tmp_path / "out.json").read_text())["grasps"][0]["T_cam_grasp"])
    dt, dr = grasp_error(best, query.T_cam_grasp)
    assert dt < 0.05 and dr < 15


def test_an_empty_store_proposes_nothing(views):
    v = views[0][0]
    result = GraspProposer(load_model(BUNDLED_MODEL), MemoryExperiences()).propose(
        v.depth, v.mask, HSR_HEAD.K
    )
    assert result.best is None and result.proposals == [] and result.nearest_distance == np.inf


def _two_walls(spacing: float = 0.002) -> np.ndarray:
    """(N, 3) camera-frame points of the tops of two straight 1 cm walls 6 cm apart (a ring's
    section through its axis, 0.03 <= |x| <= 0.04 m, |y| <= 5 cm), 1 m from the camera."""
    xs = np.concatenate([np.arange(0.03, 0.0401, spacing), -np.arange(0.03, 0.0401, spacing)])
    x, y = (a.ravel() for a in np.meshgrid(xs, np.arange(-0.05, 0.0501, spacing)))
    return np.stack([x, y, np.ones_like(x)], axis=1)


def test_a_clusters_opening_is_its_narrowest_member_fitted_at_its_pose():
    # Grasps approach along the camera's +z, centred on one wall (x = 3.5 cm), closing across it,
    # 5 mm in front of its top.
    points = _two_walls()
    T = np.eye(4)
    T[:3, 3] = [0.035, 0.0, 0.995]

    def member(width: float) -> GraspProposal:
        return GraspProposal(T.copy(), width, score=0.5)

    # Two members: a 2 cm pinch, and the same pose widened by a misplaced transfer to 8 cm. The
    # clustering keeps the widest; the refit keeps the pinch, whose fingers (5 mm either side of
    # the wall) land in free space.
    pinch, wide = member(0.02), member(0.08)
    clusters = cluster_grasps([p.T_cam_grasp for p in (pinch, wide)], [0.02, 0.08], [0.5, 0.5])
    assert len(clusters) == 1 and clusters[0].width == pytest.approx(0.08)
    (refit,) = refit_widths(clusters, [pinch, wide], points)
    assert refit.width == pytest.approx(0.02)
    assert refit.members == clusters[0].members
    # A member narrower than the wall: the opening grows over the wall (1 cm, sampled every 2 mm)
    # plus the margin, and no further (the 6 cm gap leaves the fingers room).
    (grown,) = refit_widths(cluster_grasps([T], [0.004], [0.5]), [member(0.004)], points)
    assert 0.01 + GRASP_MARGIN - 0.002 <= grown.width <= 0.01 + GRASP_MARGIN + 0.002


def test_remember_mirror_stores_the_view_and_its_mirror_as_two_groups(tmp_path, views, capsys):
    """``--mirror`` writes a second group, labelled, whose rows are the mirrored view's
    (build_group(..., mirror=True)) read back from disk, rolls and all."""
    from dgcmjax.commands import remember
    from dgcmjax.experience.record import group_from_image

    v = views[1][0]  # the mug
    np.save(tmp_path / "depth.npy", v.depth)
    np.save(tmp_path / "mask.npy", v.mask)
    (tmp_path / "grasp.json").write_text(
        json.dumps({"T_cam_grasp": v.T_cam_grasp.tolist(), "width": v.width})
    )
    K = HSR_HEAD
    db_dir = tmp_path / "db"
    args = ["--db", str(db_dir), "--depth", str(tmp_path / "depth.npy")]
    args += ["--mask", str(tmp_path / "mask.npy"), "--grasp", str(tmp_path / "grasp.json")]
    args += ["--intrinsics", f"{K.fx},{K.fy},{K.cx},{K.cy}", "--mirror"]
    assert remember.main(args) == 0
    assert "its mirrored group 6 (5 rows" in capsys.readouterr().out
    model = load_model(BUNDLED_MODEL)
    expected = group_from_image(
        model, v.depth, v.mask, HSR_HEAD.K, v.T_cam_grasp, v.width, mirror=True
    )
    with ExperienceDB.open(db_dir, model_fingerprint(BUNDLED_MODEL)) as db:
        plain, mirrored = db.groups()
        assert (plain.source, mirrored.source) == ("annotation", "annotation:mirrored")
        rows = db.get_many(list(mirrored.ids))
    for row, want in zip(rows, expected, strict=True):
        np.testing.assert_allclose(row.T_cam_grasp, want.T_cam_grasp, atol=1e-12)
        assert (row.mask == want.mask).all() and (row.roi == want.roi).all()
    assert rows[0].depth is None
    assert grasp_error(rows[0].T_cam_grasp, v.T_cam_grasp)[1] > 1.0  # not the view as seen


def test_a_group_removed_between_search_and_read_is_searched_again(tmp_path, database, views):
    """Another process removes the nearest group after the search found it and before its rows
    were read: the proposal searches again and uses the rows that are left."""
    import shutil

    model = load_model(BUNDLED_MODEL)
    shutil.copytree(database, tmp_path / "db")
    fingerprint = model_fingerprint(BUNDLED_MODEL)
    robot, other = (ExperienceDB.open(tmp_path / "db", fingerprint) for _ in range(2))
    search = robot.knn
    removed = []

    def search_then_lose_the_nearest(query, k=10):
        ids, distances = search(query, k)
        if not removed:
            removed.append(other.get(int(ids.ravel()[0])).group)
            other.remove_group(removed[0])
        return ids, distances

    robot.knn = search_then_lose_the_nearest
    v = views[1][1]
    result = GraspProposer(model, robot).propose(v.depth, v.mask, HSR_HEAD.K)
    assert removed and all(e.group != removed[0] for e in result.experiences)
    assert len(result.experiences) == len(robot) == 5  # the can's group is what is left
    robot.close()
    other.close()


def test_the_benchs_proposal_agreement_measures_what_moved():
    """bench_propose --reference compares two codes' proposals: a grasp moved 2 mm and turned
    1 degree reads so, a changed failure reason or a lost cluster is a different outcome."""
    from scipy.spatial.transform import Rotation

    from dgcmjax.commands.bench_propose import proposal_agreement

    T = np.eye(4)
    T[:3, 3] = [0.1, 0.0, 0.8]
    moved = T.copy()
    moved[:3, :3] = Rotation.from_euler("z", 1.0, degrees=True).as_matrix()
    moved[:3, 3] += [0.0, 0.002, 0.0]

    def record(T, score=0.5, reason="no-roi", clusters=1):
        grasp = {"T": T.tolist(), "width": 0.05, "score": score}
        return {
            "proposals": {"3": grasp},
            "failures": {"4": reason},
            "clusters": [grasp] * clusters,
        }

    same = proposal_agreement([record(T)], [record(T)])
    assert same == {
        "same_outcomes": True,
        "max_translation_mm": 0.0,
        "max_rotation_deg": 0.0,
        "max_width_mm": 0.0,
        "max_score_rel": 0.0,
    }
    shifted = proposal_agreement([record(T)], [record(moved, score=0.55)])
    assert shifted["same_outcomes"]
    assert shifted["max_translation_mm"] == pytest.approx(2.0)
    assert shifted["max_rotation_deg"] == pytest.approx(1.0)
    assert shifted["max_score_rel"] == pytest.approx(0.1)
    assert not proposal_agreement([record(T)], [record(T, reason="too-wide")])["same_outcomes"]
    assert not proposal_agreement([record(T)], [record(T, clusters=0)])["same_outcomes"]
