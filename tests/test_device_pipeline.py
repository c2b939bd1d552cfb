"""Pairs made on the device, held against the host's rules and arithmetic.

Each test checks the device pipeline against something it does not share code with: the host's
positive rule (render.pairs.is_positive_pair) and float64 target (render.pairs.pair_target) on
the same views, the occluder's and the noise's stated distributions, the negative mix's
expectation computed from the partner lists, and a resumed run's trajectory.
"""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest
from conftest import REPO
from scipy import stats

from configs.loader import load_config
from dgcmjax.training import device_pairs, device_pipeline, device_views, train_step
from dgcmjax.training.loop import ensure_dataset, split_objects, train
from dgcmjax.training.train_step import TrainingError
from render.dataset import open_dataset
from render.pairs import is_positive_pair, pair_target

SMOKE = REPO / "configs" / "train" / "smoke.py"
EPS32 = float(np.finfo(np.float32).eps)


@pytest.fixture(scope="module")
def smoke_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("device-pipeline-data") / "data"
    ensure_dataset(load_config(SMOKE, [f"--config.data.dir={root}"]), root.parent)
    return root


def smoke(data, *overrides):
    return load_config(SMOKE, [f"--config.data.dir={data}", *overrides])


def pipeline(data, *overrides):
    """(dataset, views on this process's devices, jitted (views, step) -> host batch)."""
    config = smoke(data, *overrides)
    ds = open_dataset(data)
    objects, _ = split_objects(ds, config.holdout_per_class)
    mesh = train_step.device_mesh()
    plan = device_pipeline.plan_views(config, ds, objects, mesh.devices.size)
    views = device_pipeline.put_views(config, ds, plan, 0, mesh)
    build = device_pipeline.make_pipeline_fn(mesh, views, config.seed)
    samples = np.asarray(views.arrays["sample_index"]).reshape(-1)

    def batch(step):
        b = jax.device_get(build(views.arrays, step))
        b["positive_sources"] = samples[b["positive_sources"]]
        b["negative_sources"] = samples[b["negative_sources"]]
        return b

    return ds, views, batch


def test_partner_lists_are_the_host_rule(smoke_data):
    ds = open_dataset(smoke_data)
    objects = sorted(set(int(ds.meta(i)["object_index"]) for i in range(len(ds))))[:2]
    share = device_views.decode_share(ds, objects)
    for slot, _ in enumerate(objects):
        first, count = int(share.object_start[slot]), int(share.object_count[slot])
        for a in range(first, first + count):
            listed = set(share.partners[share.partner_offsets[a] : share.partner_offsets[a + 1]])
            assert share.partners[share.partner_offsets[a] + share.self_position[a]] == a - first
            for b in range(first, first + count):
                host = is_positive_pair(
                    ds.visibility(int(share.sample_index[a])),
                    ds.visibility(int(share.sample_index[b])),
                )
                assert ((b - first) in listed) == (host or a == b), (a, b)


def test_missing_number_is_the_complement_of_the_list():
    rng = np.random.default_rng(0)
    lists, offsets = [], [0]
    for _ in range(40):
        n = int(rng.integers(1, 30))
        row = np.sort(rng.choice(30, size=n, replace=False))
        lists.append(row)
        offsets.append(offsets[-1] + n)
    views = {
        "partners": np.concatenate(lists).astype(np.int32),
        "partner_offsets": np.asarray(offsets, np.int32),
    }
    views = {k: jax.numpy.asarray(v) for k, v in views.items()}
    # Compiled once, as inside the step (called eagerly, each call traced its loop again: 20 s).
    find = jax.jit(device_pairs.missing_number, static_argnames="steps")
    for a, row in enumerate(lists):
        missing = np.setdiff1d(np.arange(30), row)
        found = [int(find(views, a, r, steps=5)) for r in range(len(missing))]
        assert found == list(missing), a


def test_pairs_follow_the_host_rule_and_targets_its_arithmetic(smoke_data):
    ds, _, batch = pipeline(smoke_data, "--config.batch_positive=48", "--config.batch_negative=48")
    for step in (0, 7):
        b = batch(step)
        for row, (i, e) in enumerate(b["positive_sources"]):
            vi, ve = ds[int(i)], ds[int(e)]
            assert i != e and is_positive_pair(vi, ve), (step, row)
            # float32 against float64: the rounding of a few products of metre-scale numbers,
            # relative eps32 of the largest coordinate, divided by e's smallest VD-NOC extent.
            host = pair_target(vi, ve)
            visible = b["mask_i"][row]
            scale = np.abs(ve["T_cam_obj"][:3, 3]).max() + np.abs(vi["T_cam_obj"][:3, 3]).max()
            tol = 64 * EPS32 * scale / ve["vdnoc_extent"].min()
            np.testing.assert_allclose(b["target"][row][visible], host[visible], rtol=0, atol=tol)
            assert not b["target"][row][~visible].any()
            assert (visible <= vi["mask"]).all()
        for i, e in b["negative_sources"]:
            assert not is_positive_pair(ds[int(i)], ds[int(e)])


def test_occluded_fractions_are_uniform_and_the_noise_has_its_sigma(smoke_data):
    ds, _, batch = pipeline(smoke_data, "--config.batch_positive=256", "--config.batch_negative=8")
    fractions, residuals = [], []
    for step in range(8):  # 2,048 images i
        b = batch(step)
        for row, (i, _) in enumerate(b["positive_sources"]):
            clean = ds[int(i)]
            visible = b["mask_i"][row]
            fractions.append(1 - visible.sum() / clean["mask"].sum())
            residuals.append((b["normals_i"][row] - clean["normals"])[visible].ravel())
            assert not b["normals_i"][row][~visible].any()  # hidden and background stay 0
    fractions = np.array(fractions)
    # round(f n) / n differs from f by at most 1 / (2 n); n >= 100 object pixels here, well
    # under the KS statistic's resolution at 2,048 samples (about 0.04 at p = 0.01).
    result = stats.kstest(fractions, stats.uniform(loc=0, scale=0.25).cdf)
    assert result.pvalue > 1e-3, result
    sigma = np.concatenate(residuals).std()
    assert abs(sigma / 0.01 - 1) < 0.05, sigma


def test_the_noise_stream_is_standard_normal_and_uncorrelated():
    """The noise (a hashed counter stream, not threefry) over 64 rows' images of 64 x 64 x 3:
    standard normal by a KS test, and no correlation between neighbouring samples, between the
    two halves drawn from one word, or between rows' streams (bounds: 4 standard errors)."""
    keys = jax.vmap(lambda r: device_pairs.row_key(0, 3, 0, r))(np.arange(64))
    draw = jax.jit(jax.vmap(lambda k: device_pairs.gaussian(k, (64, 64, 3))))
    x = np.asarray(draw(keys), np.float64).reshape(64, -1)
    # The table's quantiles move the CDF by at most 2^-17, far under the KS resolution here.
    assert stats.kstest(x.ravel(), "norm").pvalue > 1e-3
    half = x.shape[1] // 2
    pairs = {
        "neighbours": (x[:, :-1], x[:, 1:]),
        "one word's halves": (x[:, :half], x[:, half:]),
        "rows": (x[:-1], x[1:]),
    }
    for name, (a, b) in pairs.items():
        r = np.corrcoef(a.ravel(), b.ravel())[0, 1]
        assert abs(r) < 4 / np.sqrt(a.size), (name, r)


def test_negatives_follow_the_half_and_half_rule(smoke_data):
    ds, views, batch = pipeline(
        smoke_data, "--config.batch_positive=8", "--config.batch_negative=512"
    )
    same = total = 0
    for step in range(4):
        b = batch(step)
        objects = np.array(
            [int(ds.meta(int(g))["object_index"]) for g in b["negative_sources"].ravel()]
        )
        objects = objects.reshape(-1, 2)
        same += int((objects[:, 0] == objects[:, 1]).sum())
        total += len(objects)
    # Expected: 1/2 x the chance that the drawn view has a same-object view that is not a partner
    # (an object uniform, then its view uniform), from the partner lists themselves.
    a = {k: np.asarray(v)[0] for k, v in views.arrays.items()}
    degree = np.diff(a["partner_offsets"])
    n_objects = int(a["num_objects"])
    chance = np.mean(
        [
            np.mean(
                a["object_count"][o]
                - degree[a["object_start"][o] : a["object_start"][o] + a["object_count"][o]]
                > 0
            )
            for o in range(n_objects)
        ]
    )
    p = 0.5 * chance
    bound = 4 * np.sqrt(p * (1 - p) / total)
    assert abs(same / total - p) < bound, (same, total, p)


@pytest.mark.slow  # about a minute: three runs, each compiling its step
def test_a_resumed_device_run_follows_the_uninterrupted_one(smoke_data, tmp_path):
    def run(workdir, steps, *extra):
        config = smoke(
            smoke_data,
            "--config.input_pipeline=device",
            f"--config.steps={steps}",
            "--config.checkpoint_every=4",
            "--config.log_every=2",
            "--config.eval_every=1000",
            *extra,
        )
        return train(config, workdir, show_progress=False)

    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    run(straight, 8)
    run(resumed, 4)
    run(resumed, 8)
    read = lambda w: {  # noqa: E731
        r["step"]: r["train/loss"]
        for r in map(json.loads, (w / "metrics.jsonl").read_text().splitlines())
        if "train/loss" in r
    }
    a, b = read(straight), read(resumed)
    assert sorted(a) == sorted(b) == [2, 4, 6, 8]
    for step in a:
        assert a[step] == pytest.approx(b[step], rel=1e-5), step
    assert json.loads((straight / "run.json").read_text())["input_pipeline"] == "device"
    with pytest.raises(TrainingError, match="fields differ"):
        train(smoke(smoke_data, "--config.input_pipeline=host", "--config.steps=12"), resumed)
    # "auto" may resolve otherwise on another device count: the workdir keeps what it was.
    with pytest.raises(TrainingError, match="input_pipeline=device"):
        train_step.check_pipeline(resumed, "host", 1)
    with pytest.raises(TrainingError, match="on 1 devices"):
        train_step.check_pipeline(resumed, "device", 2)
    train_step.check_pipeline(resumed, "device", 1)


def test_views_over_the_budget_go_in_windows_or_are_refused(smoke_data, tmp_path):
    ds = open_dataset(smoke_data)
    config = smoke(smoke_data, "--config.input_pipeline=device")
    objects, _ = split_objects(ds, config.holdout_per_class)
    whole = device_pipeline.plan_views(config, ds, objects, 1)
    assert len(whole.windows) == 1 and whole.windows[0][0] == tuple(objects)
    # Half the whole share's bytes: windows of half the objects each, two resident at a time.
    budget = whole.bytes_per_device // 2
    overrides = [f"--config.device_dataset_bytes={budget}", "--config.window_steps=2"]
    plan = device_pipeline.plan_views(smoke(smoke_data, *overrides), ds, objects, 1)
    assert len(plan.windows) >= 2 and plan.bytes_per_device <= budget // 2
    dealt = sorted(k for window in plan.windows for k in window[0])
    assert dealt == sorted(objects)  # every object in exactly one window
    W = len(plan.windows)
    assert [plan.window_of(k) for k in range(4)] == [0, 0, 1, 1]  # window_steps = 2
    assert plan.window_of(2 * W) == 0 and plan.window_of(2 * W - 1) == W - 1  # and round again
    # Batches of a window draw from its objects alone, and training crosses windows.
    config = smoke(smoke_data, "--config.input_pipeline=device", *overrides)
    mesh = train_step.device_mesh()
    loader = device_pipeline.WindowLoader(config, ds, plan, mesh)
    try:
        for step in (0, 2, 3):
            views = loader.views(step)
            build = device_pipeline.make_pipeline_fn(mesh, views, config.seed)
            b = jax.device_get(build(views.arrays, step))
            samples = np.asarray(views.arrays["sample_index"]).reshape(-1)
            sources = np.concatenate([b["positive_sources"], b["negative_sources"]]).ravel()
            drawn = {int(ds.meta(int(samples[v]))["object_index"]) for v in sources}
            assert drawn <= set(plan.windows[plan.window_of(step)][0]), step
    finally:
        loader.close()
    steps = ["--config.steps=6", "--config.log_every=2", "--config.eval_every=1000"]
    last = train(
        smoke(smoke_data, "--config.input_pipeline=device", *overrides, *steps),
        tmp_path / "w",
        show_progress=False,
    )
    assert np.isfinite(last["loss"])
    tiny = smoke(smoke_data, "--config.input_pipeline=device", "--config.device_dataset_bytes=1000")
    with pytest.raises(TrainingError, match="device_dataset_bytes"):
        device_pipeline.choose(tiny, ds, objects, 1)
    auto = smoke(smoke_data, "--config.device_dataset_bytes=1000")
    assert device_pipeline.choose(auto, ds, objects, 1) == ("host", None)
    assert device_pipeline.choose(smoke(smoke_data), ds, objects, 1)[0] == "device"


TWO_DEVICES = r"""
import os
flags = os.environ.get("XLA_FLAGS", "")  # the suite's own flags, kept
os.environ["XLA_FLAGS"] = flags + " --xla_force_host_platform_device_count=2"
import collections, json, re, sys
import jax, numpy as np
from configs.loader import load_config
from dgcmjax.training import device_pipeline, train_step
from dgcmjax.training.batches import PairBatch
from dgcmjax.training.loop import split_objects
from render.dataset import open_dataset

def collectives(compiled):
    ops = re.findall(r"[ =](all-reduce|collective-permute|all-to-all|all-gather|reduce-scatter)"
                     r"(?:-start)?\(", compiled.as_text())
    return dict(collections.Counter(ops))

config = load_config(sys.argv[1], ["--config.data.dir=" + sys.argv[2]])
ds = open_dataset(sys.argv[2])
objects, _ = split_objects(ds, config.holdout_per_class)
mesh = train_step.device_mesh()
graphdef, _, state, optimizer = train_step.build(config)
state = jax.device_put(state, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))
S = config.model.crop_size
layout = PairBatch.layout(config.batch_positive, config.batch_negative, S)
batch = {n: np.zeros(s, d) for n, s, d in layout if n != "sources"}
host = train_step.make_step(graphdef, optimizer, mesh)
host = collectives(host.lower(state, train_step.shard_batch(batch, mesh)).compile())
plan = device_pipeline.plan_views(config, ds, objects, mesh.devices.size)
views = device_pipeline.put_views(config, ds, plan, 0, mesh)
step = device_pipeline.make_device_step(graphdef, optimizer, mesh, views, config.seed)
device = collectives(step.lower(state, views.arrays).compile())
# Batch norm on each device's rows: the averages are the step's only collectives, and the step's
# loss and statistics are the means of what one device computes from each device's rows.
local = device_pipeline.make_device_step(graphdef, optimizer, mesh, views, config.seed, "device")
local_counts = collectives(local.lower(state, views.arrays).compile())
print("COLLECTIVES " + json.dumps({"host": host, "device": device, "local": local_counts}))
# The averages travel as one buffer a dtype: the same values, dtypes and shapes as lax.pmean's
# leaf by leaf.
tree = {"w": np.arange(24.0, dtype=np.float32).reshape(2, 3, 4), "b": np.ones((2, 2), np.float32),
        "n": np.array([[1, 2], [3, 5]], np.int32)}
spec = jax.sharding.PartitionSpec("data")
mapped = lambda f: jax.jit(jax.shard_map(f, mesh=mesh, in_specs=spec,
                                         out_specs=jax.sharding.PartitionSpec(), check_vma=False))
flat = mapped(train_step.mean_over_devices)(tree)
leafwise = mapped(lambda t: jax.lax.pmean(t, "data"))(tree)
for a, b in zip(jax.tree.leaves(flat), jax.tree.leaves(leafwise), strict=True):
    assert a.dtype == b.dtype and a.shape == b.shape and (np.asarray(a) == np.asarray(b)).all()
rows = jax.device_get(device_pipeline.make_pipeline_fn(mesh, views, config.seed)(views.arrays, 0))
params, stats = jax.device_get(state["params"]), jax.device_get(state["batch_stats"])
new, metrics = local(state, views.arrays)
halves = []
for d in range(2):
    half = {k: v[d * len(v) // 2 : (d + 1) * len(v) // 2] for k, v in rows.items()
            if not k.endswith("_sources")}
    loss, (_, new_stats) = jax.jit(train_step.loss_and_metrics, static_argnums=0)(
        graphdef, params, stats, half)
    halves.append((float(loss), new_stats))
expected = (halves[0][0] + halves[1][0]) / 2
assert abs(float(metrics["loss"]) - expected) <= 1e-5 * abs(expected), (metrics["loss"], expected)
for got, a, b in zip(*(jax.tree.leaves(t) for t in (new["batch_stats"], halves[0][1], halves[1][1]))):
    np.testing.assert_allclose(np.asarray(got), (np.asarray(a) + np.asarray(b)) / 2, rtol=1e-4, atol=1e-6)
# Device d's rows come from device d's share of the objects (dealt round-robin).
built = jax.device_get(device_pipeline.make_pipeline_fn(mesh, views, config.seed)(views.arrays, 3))
samples = np.asarray(views.arrays["sample_index"]).reshape(-1)
per_share = views.arrays["sample_index"].shape[1]
for key, rows in (("positive_sources", config.batch_positive), ("negative_sources", config.batch_negative)):
    for r, (i, e) in enumerate(built[key]):
        d = r // (rows // 2)
        assert i // per_share == d and e // per_share == d, (key, r, i, e)
        shares = sorted(objects)[d::2]
        assert int(ds.meta(int(samples[i]))["object_index"]) in shares
print("ok")
"""


def test_the_step_holds_no_resharding_and_each_device_draws_from_its_share(smoke_data):
    """On 2 devices the compiled steps (batches from the host, or built on the devices) hold
    all-reduces alone: no collective-permute or all-to-all moves rows between devices. With
    ``batch_norm_stats = "device"`` the step is each device's update on its own rows, averaged:
    its loss and new statistics are the means of those computed from each device's rows alone."""
    result = subprocess.run(
        [sys.executable, "-c", TWO_DEVICES, str(SMOKE), str(smoke_data)],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        cwd=REPO,
        timeout=600,
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    line = next(x for x in result.stdout.splitlines() if x.startswith("COLLECTIVES "))
    counts = json.loads(line.split(" ", 1)[1])
    for kind, ops in counts.items():
        assert ops.get("all-reduce", 0) > 0, (kind, ops)
        assert set(ops) == {"all-reduce"}, (kind, ops)
    # Per-device statistics: the gradients', statistics' and metrics' means, at most one each
    # (XLA's combiner may merge them), against one a batch-norm layer with global statistics.
    assert counts["local"]["all-reduce"] <= 3 < counts["device"]["all-reduce"], counts
    assert result.stdout.strip().endswith("ok")


def test_the_occluder_hides_a_half_plane_of_the_drawn_count(smoke_data):
    """Every hidden pixel lies further along the direction than every visible one, and the
    count is round(fraction n) up to pixels tied at the edge (checked against the host rule)."""
    ds = open_dataset(smoke_data)
    masks = [ds[i]["mask"] for i in range(0, len(ds), max(1, len(ds) // 40))]
    S = masks[0].shape[0]
    rows, cols = np.meshgrid(np.arange(S), np.arange(S), indexing="ij")
    occlude = jax.jit(device_pairs.occluder, static_argnums=2)
    for k, mask in enumerate(masks * 5):
        key = jax.random.key(k)
        hidden, fraction = jax.device_get(occlude(key, mask, 0.5))
        _, k_angle = jax.random.split(key)
        angle = float(jax.random.uniform(k_angle, (), jax.numpy.float32, 0.0, 2 * np.pi))
        along = cols * np.cos(angle) + rows * np.sin(angle)
        want = round(float(fraction) * mask.sum())
        assert not (hidden & ~mask).any()
        assert int(hidden.sum()) == want, (k, int(hidden.sum()), want)
        if hidden.any() and (mask & ~hidden).any():
            # the occluder's direction is fixed-point, 4e-6 rad: 3e-4 px across the crop
            assert along[hidden].min() >= along[mask & ~hidden].max() - 1e-3, k
