"""Bad counts and objects given to render.generate: one line on stderr, exit 2, nothing written."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import trimesh
from conftest import REPO, SMOKE, TINY_FLAGS, tiny_data_config

from configs.loader import ConfigError
from render.dataset import open_dataset
from render.dataset_plan import check_num_shards, parse_shard_indices
from render.generate import generate, main
from render.objects import MeshFileError


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--num-shards", "-2"], "--num-shards -2: must be an integer >= 1"),
        (["--num-shards", "0"], "--num-shards 0"),
        (["--num-shards", "16"], "use --num-shards 15 or fewer"),  # 2 a shard: the 16th empty
        (["--num-shards", "31"], "would be empty"),
        (["--config.samples_per_shard=0"], "samples_per_shard=0: must be an integer >= 1"),
        (["--config.samples_per_shard=70000"], "must be at most 65,533"),
        (["--config.poses_per_object=0"], "poses_per_object=0: must be an integer >= 1"),
        (["--config.scales_per_pose=-1"], "scales_per_pose=-1"),
        (["--config.depth_resolution_m=1e-6"], "uint16"),
        (["--config.compress_level=12"], "compress_level=12"),
        (["--workers", "0"], "--workers 0: must be an integer >= 1"),
        (["--shard-index", "3-1"], "the range 3-1 is reversed; write 1-3"),
        (["--shard-index", "3"], "--shard-index 3 is out of range: the dataset has 3 shards"),
        (["--shard-index", "-1"], "'-1' is not K or A-B"),
        (["--shard-index", "a"], "'a' is not K or A-B"),
        (["--shard-index", ","], "names no shard"),
    ],
)
def test_bad_counts_are_one_line_and_exit_2_before_anything_is_written(
    tmp_path, capsys, flags, message
):
    out = tmp_path / "data"
    code = main(["--config", str(SMOKE), "--out", str(out), *TINY_FLAGS, *flags])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("error: ") and err.count("\n") == 1, err
    assert message in err
    assert not out.exists()


def test_the_command_line_prints_no_traceback(tmp_path):
    out = tmp_path / "data"
    result = subprocess.run(
        [sys.executable, "-m", "render.generate", "--config", str(SMOKE), "--out", str(out)]
        + ["--num-shards", "-2"],
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0 and "Traceback" not in result.stderr
    assert not out.exists()


def test_shard_counts_that_fit_every_shard_are_accepted():
    for total in (1, 7, 30, 166_100):
        for n in range(1, min(total, 60) + 1):
            try:
                check_num_shards(n, total, 10)
            except ConfigError:
                per = -(-total // n)
                assert (n - 1) * per >= total  # refused only when a shard would be empty
            else:
                per = -(-total // n)
                assert (n - 1) * per < total <= n * per
    assert parse_shard_indices("2, 0-1,1", 3) == [0, 1, 2]


def cm_box(tmp_path, side_cm: float = 10.0):
    path = tmp_path / "box_cm.stl"
    trimesh.creation.box(extents=[side_cm, side_cm * 0.6, side_cm * 0.4]).export(path)
    return path


def test_an_ambiguous_mesh_unit_is_refused_and_leaves_nothing(tmp_path):
    """A 10 cm box written in centimetres reads as 10 cm or (in mm) 1 cm: generation asks for
    the unit and writes nothing."""
    path = cm_box(tmp_path)
    out = tmp_path / "data"
    with pytest.raises(MeshFileError, match=r"box_cm\.stl.*ambiguous.*PATH:CLASS:UNIT"):
        generate(tiny_data_config(objects=f"can,{path}:box"), out, workers=1, show_progress=False)
    assert not out.exists()


def test_a_mesh_item_names_its_unit(tmp_path):
    path = cm_box(tmp_path)
    cfg = tiny_data_config(objects=f"can,{path}:box:cm", poses_per_object=1)
    generate(cfg, tmp_path / "data", workers=1, show_progress=False)
    ds = open_dataset(tmp_path / "data")
    assert ds.class_names == ["can", "box"]
    np.testing.assert_allclose(sorted(ds.objects[1].mesh.extents), [0.04, 0.06, 0.1], atol=1e-6)
    assert ds.manifest["objects"][1]["params"]["units"] == "cm"
    assert ds[len(ds) - 1]["mask"].sum() > 50
