"""Generated datasets: contents against their own geometry, determinism, resume, bad input."""

import contextlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import zipfile

import numpy as np
import pytest
from conftest import REPO, SMOKE, tiny_data_config

from configs.loader import ConfigError, load_config
from render.dataset import open_dataset
from render.generate import generate
from render.manifest import DatasetError
from render.preprocess import to_vdnoc
from render.shards import ShardError

CONTRACT_KEYS = {
    "normals",
    "vdnoc",
    "obj_coords",
    "mask",
    "depth",
    "T_cam_obj",
    "scale",
    "vdnoc_center",
    "vdnoc_extent",
    "crop_box",
    "K",
    "K_crop",
    "object_id",
    "class_name",
    "visible",
}


def test_samples_hold_the_contract(tiny_dataset):
    ds = open_dataset(tiny_dataset)
    assert len(ds) == 3 * 2 * 5
    s = ds[7]
    assert set(s) >= CONTRACT_KEYS
    S = ds.manifest["crop_size"]
    assert s["normals"].shape == s["vdnoc"].shape == s["obj_coords"].shape == (S, S, 3)
    assert s["mask"].dtype == bool and s["depth"].dtype == np.float32
    m = s["mask"]
    assert m.sum() > 100
    assert (s["normals"][~m] == 0).all() and (s["vdnoc"][~m] == 0).all()
    np.testing.assert_allclose(np.linalg.norm(s["normals"][m], axis=-1), 1, atol=0.02)
    assert s["normals"][m][:, 2].mean() < -0.3  # facing the camera
    # Within [-1, 1] up to float32 rounding: a point ~1 m from the camera carries ~6e-8 m of it,
    # and dividing by a half extent down to ~1 cm (a flat face seen head-on) makes that ~6e-6.
    assert np.abs(s["vdnoc"][m]).max() <= 1 + 1e-5
    assert s["class_name"] in {"can", "mug", "box"}


def test_object_coordinates_map_back_onto_each_pixel_ray(tiny_dataset):
    ds = open_dataset(tiny_dataset)
    for i in (0, 13, 29):
        s = ds[i]
        m = s["mask"]
        T, scale = s["T_cam_obj"], s["scale"]
        X = (s["obj_coords"][m] * scale) @ T[:3, :3].T + T[:3, 3]
        rows, cols = np.nonzero(m)
        ray = np.stack(
            [
                (cols + 0.5 - s["K_crop"][0, 2]) / s["K_crop"][0, 0],
                (rows + 0.5 - s["K_crop"][1, 2]) / s["K_crop"][1, 1],
                np.ones(len(rows)),
            ],
            -1,
        )
        np.testing.assert_allclose(X, ray * s["depth"][m][:, None], atol=2e-4)
        # ... and the points lie on the object's surface (its canonical mesh).
        obj = ds.objects[s["object_index"]]
        _, distance, _ = obj.mesh.nearest.on_surface(s["obj_coords"][m][::7])
        assert np.median(distance) < 1e-3


def test_vdnoc_is_equation_one_of_the_stored_depth(tiny_dataset):
    s = open_dataset(tiny_dataset)[3]
    m = s["mask"]
    rows, cols = np.nonzero(m)
    K = s["K_crop"]
    pts = (
        np.stack(
            [
                (cols + 0.5 - K[0, 2]) / K[0, 0],
                (rows + 0.5 - K[1, 2]) / K[1, 1],
                np.ones(len(rows)),
            ],
            -1,
        )
        * s["depth"][m][:, None]
    )
    lo, hi = pts.min(0), pts.max(0)
    np.testing.assert_allclose(s["vdnoc_center"], (lo + hi) / 2, atol=1e-6)
    np.testing.assert_allclose(
        s["vdnoc"][m], to_vdnoc(pts, (lo + hi) / 2, (hi - lo) / 2), atol=1e-5
    )


def test_storage_stays_under_the_budget(tiny_dataset):
    """The shards hold what the format says and little more (render.shards): per sample the
    mask as bits (S * S / 8 bytes), 5 bytes (uint16 depth + 3 int8 normals) per mask pixel, the
    visible points as bits and its row of meta.npz (META_FIELDS' bytes, 376), plus at most 128
    bytes of ZIP headers for its member (local 30 + central 46 + twice its 21-character name =
    118); per shard at most 4 KB more (meta.npz's 12 .npy headers of 128 bytes and their ZIP
    entries, shard.json, the end of archive: ~3.3 KB measured). The tiny dataset comes to
    ~18.7 KB a sample against a bound 0.5% above; storing anything more per sample (a float32
    image, unpacked bits, a second copy) breaks it, where the 200 KB this test allowed before
    did not notice a 64 KB float32 depth crop added to every sample."""
    from render.shards import META_FIELDS

    ds = open_dataset(tiny_dataset)
    shards = sorted((tiny_dataset / "shards").glob("*.zip"))
    size = sum(p.stat().st_size for p in shards)
    S = ds.manifest["crop_size"]
    meta = sum(np.dtype(t).itemsize * int(np.prod(shape)) for t, shape in META_FIELDS.values())
    payload = 0
    for i in range(len(ds)):
        s = ds[i]
        payload += (S * S + 7) // 8 + 5 * int(s["mask"].sum()) + s["visible"].nbytes + meta
    bound = payload + 128 * len(ds) + 4096 * len(shards)
    assert size <= bound, (size / len(ds), bound / len(ds))
    if ds.manifest["config"]["compress_level"] == 0:  # stored: every payload byte is there
        assert size >= payload, (size, payload)


def test_dataset_is_self_contained(tiny_dataset):
    import trimesh

    manifest = json.loads((tiny_dataset / "manifest.json").read_text())
    assert manifest["seed"] == 0 and manifest["versions"]["mujoco"]
    for entry in manifest["objects"]:
        mesh = trimesh.load(tiny_dataset / entry["mesh"], force="mesh")
        np.testing.assert_allclose(mesh.extents, entry["extents_m"], atol=1e-6)


def shard_arrays(root, k):
    with zipfile.ZipFile(root / "shards" / f"{k:05d}.zip") as zf:
        return {n: zf.read(n) for n in zf.namelist()}


def test_a_shard_is_a_pure_function_of_config_and_index(tmp_path, tiny_dataset):
    """Shard 2 alone, made by two worker processes elsewhere, is byte-identical."""
    generate(
        tiny_data_config(), tmp_path / "b", workers=2, shard_indices="2,1", show_progress=False
    )
    assert sorted(p.name for p in (tmp_path / "b" / "shards").iterdir()) == [
        "00001.zip",
        "00002.zip",
    ]
    assert shard_arrays(tiny_dataset, 2) == shard_arrays(tmp_path / "b", 2)
    with pytest.raises(DatasetError, match="not generated yet"):
        open_dataset(tmp_path / "b")


def test_killed_generation_resumes_without_loss(tmp_path):
    out = tmp_path / "data"
    cmd = [
        sys.executable,
        "-m",
        "render.generate",
        "--config",
        str(SMOKE),
        "--out",
        str(out),
        "--workers",
        "1",
        "--config.objects=can,box",
        "--config.instances_per_class=1",
        "--config.poses_per_object=30",
        "--config.samples_per_shard=30",
    ]
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        cmd, cwd=REPO, env=env, stderr=subprocess.DEVNULL, start_new_session=True
    )
    shards = out / "shards"
    deadline = time.time() + 120
    while time.time() < deadline and len(list(shards.glob("*.zip"))) < 2:
        time.sleep(0.005)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done = {p.name: p.stat().st_mtime_ns for p in shards.glob("*.zip")}
    assert 2 <= len(done) < 10, "the kill should land mid-run"
    for p in shards.glob("*.zip"):
        zipfile.ZipFile(p).testzip()  # every published shard is complete
    subprocess.run(cmd, cwd=REPO, env=env, check=True, capture_output=True)
    assert not list(shards.glob("*.tmp-*"))
    ds = open_dataset(out)
    assert len(ds) == 300
    for name, mtime in done.items():  # kept, not rewritten
        assert (shards / name).stat().st_mtime_ns == mtime
    for shard in ds.shards:
        shard.verify()


def test_corrupt_and_truncated_shards_are_named(tmp_path, tiny_dataset):
    root = tmp_path / "copy"
    shutil.copytree(tiny_dataset, root)
    victim = root / "shards" / "00001.zip"
    data = bytearray(victim.read_bytes())
    victim.write_bytes(bytes(data[: len(data) // 2]))
    ds = open_dataset(root)
    with pytest.raises(ShardError, match="00001.zip"):
        ds[12]
    ds[0]  # other shards still read
    # Flip bytes inside a member: the CRC catches it.
    other = root / "shards" / "00002.zip"
    blob = bytearray(other.read_bytes())
    blob[200:220] = bytes(b ^ 0xFF for b in blob[200:220])
    other.write_bytes(bytes(blob))
    with pytest.raises(ShardError, match="00002.zip"):
        open_dataset(root)[20]


def test_another_config_in_the_same_directory_is_refused(tmp_path, tiny_dataset):
    root = tmp_path / "copy"
    shutil.copytree(tiny_dataset, root)
    with pytest.raises(DatasetError, match="seed"):
        generate(tiny_data_config(seed=3), root, workers=1, show_progress=False)


def test_typo_in_a_config_key_names_it():
    with pytest.raises(ConfigError, match="poses_per_objekt.*poses_per_object"):
        load_config(SMOKE, ["--config.poses_per_objekt=3"])


def test_overrides_keep_types():
    cfg = load_config(
        SMOKE, ["--config.scale_range=(0.9, 1.1)", "--config.objects=can", "--config.camera.fx=500"]
    )
    assert cfg.scale_range == (0.9, 1.1) and cfg.objects == "can" and cfg.camera.fx == 500.0
    with pytest.raises(ConfigError):
        load_config(SMOKE, ["--config.poses_per_object=many"])


def test_missing_dataset_directory_says_how_to_make_one(tmp_path):
    with pytest.raises(DatasetError, match="render.generate"):
        open_dataset(tmp_path)


def test_a_users_mesh_file_becomes_a_class(tmp_path):
    from render.objects import make_procedural

    mesh = make_procedural("jar", 3, 1).mesh.copy()
    mesh.apply_scale(1000.0)  # millimetres, as many CAD exports
    path = tmp_path / "drill.stl"
    mesh.export(path)
    cfg = tiny_data_config(objects=f"can,{path}:drill", poses_per_object=1)
    generate(cfg, tmp_path / "data", workers=1, show_progress=False)
    ds = open_dataset(tmp_path / "data")
    assert ds.class_names == ["can", "drill"]
    s = ds[len(ds) - 1]
    assert s["class_name"] == "drill" and s["mask"].sum() > 100
    np.testing.assert_allclose(ds.objects[1].mesh.extents, mesh.extents / 1000.0, atol=1e-4)


def test_a_missing_mesh_file_is_named_on_the_command_line(tmp_path):
    missing = tmp_path / "nowhere" / "cup.obj"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "render.generate",
            "--config",
            str(SMOKE),
            "--out",
            str(tmp_path / "d"),
            f"--config.objects=can,{missing}:cup",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    assert result.returncode == 2
    assert str(missing) in result.stderr and "Traceback" not in result.stderr


# -- manifests and shards that generation could not have written -------------------------------
def edited_copy(tmp_path, tiny_dataset, edit):
    root = tmp_path / "copy"
    shutil.copytree(tiny_dataset, root)
    manifest = json.loads((root / "manifest.json").read_text())
    edit(manifest)
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root


def _set(path, value):
    def edit(m):
        *parents, leaf = path
        for key in parents:
            m = m[key]
        m[leaf] = value

    return edit


@pytest.mark.parametrize(
    ("edit", "field"),
    [
        (_set(["num_shards"], "3"), "num_shards"),
        (_set(["num_shards"], -2), "num_shards"),
        (_set(["samples_per_shard"], -160), "samples_per_shard"),
        (_set(["samples_per_shard"], 0), "samples_per_shard"),
        (_set(["num_samples"], 31), "num_samples"),
        (_set(["num_samples"], 30.0), "num_samples"),
        (_set(["crop_size"], "128"), "crop_size"),
        (_set(["depth_resolution_m"], 0), "depth_resolution_m"),
        (_set(["intrinsics", "fx"], -538.0), "intrinsics.fx"),
        (_set(["config", "poses_per_object"], 0), "config.poses_per_object"),
        (_set(["objects"], []), "objects"),
        (_set(["objects", 0, "object_id"], 5), "objects[0].object_id"),
        (_set(["objects", 1, "object_id"], "can-000"), "objects[1].object_id"),
        (_set(["objects", 0, "arrays"], "../../etc/passwd"), "objects[0].arrays"),
        (_set(["objects", 2, "num_surface_points"], True), "objects[2].num_surface_points"),
        (_set(["objects", 0, "symmetry"], "spherical"), "objects[0].symmetry"),
        (_set(["format"], 2), "format"),
        (lambda m: m.pop("objects"), "objects"),
        # Fields that disagree with the manifest's own config, or that it never has (fx
        # doubled and an unknown key were accepted, and training ran on them).
        (lambda m: m["intrinsics"].update(fx=2 * m["intrinsics"]["fx"]), "intrinsics"),
        (_set(["intrinsics", "skew"], 0.0), "intrinsics"),
        (_set(["crop_size"], 64), "crop_size"),
        (_set(["seed"], 7), "seed"),
        (_set(["depth_resolution_m"], 2e-4), "depth_resolution_m"),
        (_set(["config", "camera", "cx"], 1.0), "intrinsics"),
        (_set(["comment"], "edited"), "comment"),
        (_set(["objects", 1, "colour"], "red"), "objects[1].colour"),
    ],
)
def test_a_hand_edited_manifest_is_refused_naming_the_field(tmp_path, tiny_dataset, edit, field):
    root = edited_copy(tmp_path, tiny_dataset, edit)
    with pytest.raises(DatasetError) as error:
        open_dataset(root)
    assert f"field {field!r}" in str(error.value) and "manifest.json" in str(error.value)


def rewrite_shard(root, k, change):
    """Rewrite shard k with valid CRCs after ``change(members)`` edits its member dict."""
    path = root / "shards" / f"{k:05d}.zip"
    with zipfile.ZipFile(path) as zf:
        members = {n: zf.read(n) for n in zf.namelist()}
    change(members)
    with zipfile.ZipFile(path, "w") as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return path


def edit_meta(edit):
    def change(members):
        with np.load(io.BytesIO(members["meta.npz"])) as z:
            meta = {k: z[k] for k in z.files}
        edit(meta)
        buf = io.BytesIO()
        np.savez(buf, **meta)
        members["meta.npz"] = buf.getvalue()

    return change


def _short_blob(members):
    members["samples/000000012.bin"] = members["samples/000000012.bin"][:-40]


def _drop_k_crop(meta):
    del meta["K_crop"]


def _object_minus_one(meta):
    meta["object_index"][2] = -1


def _shift_samples(meta):
    meta["sample_index"] += 1


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (_short_blob, "sample 12 is unreadable"),
        (edit_meta(_drop_k_crop), "lacks the per-sample field 'K_crop'"),
        (edit_meta(_object_minus_one), "object index -1"),
        (edit_meta(_shift_samples), "does not hold samples 10-19"),
    ],
)
def test_a_shard_with_valid_crcs_but_wrong_contents_is_a_shard_error(
    tmp_path, tiny_dataset, change, message
):
    root = tmp_path / "copy"
    shutil.copytree(tiny_dataset, root)
    rewrite_shard(root, 1, change)
    ds = open_dataset(root)
    ds[0]  # other shards still read
    with pytest.raises(ShardError) as error:
        ds[12]
    assert "00001.zip" in str(error.value) and message in str(error.value)
    assert "rerun the same `python -m render.generate" in str(error.value)


def test_a_killed_worker_process_is_an_error_not_a_hang(tmp_path, tiny_dataset):
    """SIGKILL one of two worker processes mid-shard: generation stops with a DatasetWriteError
    saying so, no temporary file is left, and the same call then finishes the dataset."""
    import threading

    from render.manifest import DatasetWriteError
    from render.tempfiles import HOST, temp_owner

    out = tmp_path / "data"
    killed: list[int] = []
    stop = threading.Event()

    def kill_first_writer():
        while not stop.is_set() and not killed:
            for tmp in (out / "shards").glob("*.tmp-*") if (out / "shards").is_dir() else ():
                owner = temp_owner(tmp.name)
                if owner and owner[0] == HOST and owner[1] != os.getpid():
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(owner[1], signal.SIGKILL)
                        killed.append(owner[1])
                        break
            time.sleep(0.002)

    watcher = threading.Thread(target=kill_first_writer)
    watcher.start()
    try:
        with pytest.raises(DatasetWriteError, match="worker process .* died"):
            generate(tiny_data_config(), out, workers=2, show_progress=False)
    finally:
        stop.set()
        watcher.join()
    assert killed
    assert not list(out.rglob("*.tmp-*"))
    generate(tiny_data_config(), out, workers=2, show_progress=False)
    for k in range(3):
        assert shard_arrays(out, k) == shard_arrays(tiny_dataset, k)
