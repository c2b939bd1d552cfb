"""``python -m render.preview`` and ``python -m render.bench`` end to end on the tiny dataset: the
contact sheet shows the dataset's own samples (masks found in it, unit normals), and every
benchmark figure is measured on what the run rendered (counts, bytes, ratios of its rates)."""

import json
import math
import os

import numpy as np
from conftest import SMOKE, TINY_DATA, TINY_FLAGS
from PIL import Image

from render import bench, preview
from render.dataset import open_dataset
from render.shards import shard_name

ROW = preview.TILE + preview.LABEL_H  # pixels a sheet row takes
BACKGROUND = (20, 20, 20)  # the sheet's colour where a row has no tile


def sheet_tile(sheet: np.ndarray, row: int, col: int) -> np.ndarray:
    """The (TILE, TILE, 3) image of one tile of a contact sheet, its label strip left out."""
    top = row * ROW + preview.LABEL_H
    left = col * preview.TILE
    return sheet[top : top + preview.TILE, left : left + preview.TILE]


def test_the_preview_sheet_shows_the_datasets_samples(tmp_path, tiny_dataset, capsys):
    out = tmp_path / "sheet.png"
    args = [str(tiny_dataset), "--out", str(out), "--samples", "4", "--pairs", "2", "--seed", "3"]
    assert preview.main(args) == 0
    assert str(out) in capsys.readouterr().out
    sheet = np.asarray(Image.open(out).convert("RGB"))
    ds = open_dataset(tiny_dataset)
    assert ds.size == preview.TILE  # the tiles are the crops, pixel for pixel
    rows, rest = divmod(sheet.shape[0], ROW)
    assert rest == 0 and sheet.shape[1] == 4 * preview.TILE
    # 4 sample rows, then up to 2 positive and 2 negative pair rows (random search can miss).
    assert 4 <= rows <= 8
    masks = [ds[i]["mask"] for i in range(len(ds))]
    shown = []
    for r in range(4):
        mask = sheet_tile(sheet, r, 3)[..., 0] > 127
        found = [i for i, m in enumerate(masks) if np.array_equal(m, mask)]
        assert found, f"row {r}'s mask is no sample's of {tiny_dataset}"
        shown.append(found[0])
        # The normals tile decodes to unit vectors on the object (quantised twice, to 1/127 and
        # 1/127.5 a channel: |n| within 3 * 2/127 of 1) and is black off it.
        rgb = sheet_tile(sheet, r, 1).astype(np.float64)
        normals = rgb[mask] / 127.5 - 1.0
        assert np.abs(np.linalg.norm(normals, axis=1) - 1.0).max() < 6 / 127
        assert not rgb[~mask].any()
    assert len(set(shown)) == 4  # four different samples (drawn without replacement)
    for r in range(4, rows):  # a pair row: a positive one has 4 tiles, a negative one 2
        tiles = [sheet_tile(sheet, r, c) for c in range(4)]
        filled = [not np.all(t == BACKGROUND) for t in tiles]
        assert filled in ([True] * 4, [True, True, False, False]), filled


def test_the_bench_reports_what_it_rendered(tmp_path, tiny_dataset, capsys):
    """One shard of the tiny config, one round, one worker: the counts are the shard's, the
    bytes per sample the very shard's bytes (generation is deterministic, so the tiny dataset's
    shard 0 is the same file), and the derived figures are ratios of the measured ones."""
    out = tmp_path / "bench.json"
    args = ["--config", str(SMOKE), *TINY_FLAGS, "--shards", "1", "--rounds", "1"]
    assert bench.main([*args, "--workers", "1", "--ray", "none", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert json.loads(capsys.readouterr().out) == report  # printed and written alike
    per_shard = TINY_DATA["samples_per_shard"]
    assert report["shards"] == [0] and report["samples"] == per_shard
    # Shard 0 holds object 0 (the can): its 2 poses x 5 scales are exactly one shard.
    assert report["classes"] == ["can"]
    shard_bytes = (tiny_dataset / "shards" / shard_name(0)).stat().st_size
    assert report["bytes_per_sample"] == shard_bytes / per_shard
    assert report["workers"] == 1 and report["cpu_count"] == os.cpu_count()
    (one,) = report["rounds"]
    for key in ("samples_per_s_1worker", "render_only_per_s", "pipeline_vs_render"):
        assert report[key] == one[key]
    rates = ("samples_per_s", "samples_per_s_1worker", "render_only_per_s")
    assert all(math.isfinite(report[k]) and report[k] > 0 for k in rates)
    assert math.isclose(
        report["pipeline_vs_render"], one["samples_per_s_1worker"] / one["render_only_per_s"]
    )
    assert math.isclose(
        report["workers_speedup"], report["samples_per_s"] / report["samples_per_s_1worker"]
    )
    # The stages are parts of the one-worker pipeline's time: their sum is no more than it.
    stage_ms = report["stage_ms"]
    assert {"render", "pose"} <= set(stage_ms) and all(v >= 0 for v in stage_ms.values())
    assert sum(stage_ms.values()) <= 1e3 / report["samples_per_s_1worker"]
    assert 0.0 <= report["recrop_rate"] <= 1.0
    assert report["samples_per_s_ray"] is None
    assert report["ray"] == ("not run (--ray none)" if bench.ray_available() else "not installed")
