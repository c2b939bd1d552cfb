"""Training: data-parallel equivalence, one compilation, resume, divergence, config checks, logs."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from conftest import REPO

from configs.loader import load_config
from dgcmjax.training.loop import data_config_of, ensure_dataset, train
from dgcmjax.training.train_step import TrainingError
from render.dataset_plan import check_config
from render.pairs import is_positive_pair

SMOKE = REPO / "configs" / "train" / "smoke.py"


@pytest.fixture(scope="session")
def smoke_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("train-data") / "data"
    ensure_dataset(load_config(SMOKE, [f"--config.data.dir={root}"]), root.parent)
    return root


def smoke(data, *overrides):
    return load_config(SMOKE, [f"--config.data.dir={data}", *overrides])


def read_metrics(workdir):
    rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    return {r["step"]: r for r in rows if "train/loss" in r}


def test_pair_batches_are_deterministic_and_labelled_right(smoke_data):
    from dgcmjax.training.batches import PairSampler
    from render.dataset import open_dataset

    ds = open_dataset(smoke_data)
    sampler = PairSampler(ds, range(len(ds.object_ids)), 4, 4, seed=0)
    a, b = sampler.batch(7), sampler.batch(7)
    assert a.normals_i.shape[0] == a.target.shape[0] == 4 and a.negative_i.shape[0] == 4
    for key, value in a.arrays().items():
        np.testing.assert_array_equal(value, b.arrays()[key])
    assert not np.array_equal(a.normals_i, sampler.batch(8).normals_i)
    for n, (i, e) in enumerate(a.sources):
        assert is_positive_pair(ds[int(i)], ds[int(e)]) == (n < 4)
    # Occlusion hides at most a quarter of i's object and zeroes normals and target together.
    for n in range(4):
        full = ds[int(a.sources[n, 0])]["mask"]
        kept = a.mask_i[n]
        assert (kept <= full).all() and kept.sum() >= 0.75 * full.sum() - 1
        assert (a.target[n][~kept] == 0).all() and (a.normals_i[n][full & ~kept] == 0).all()


def test_the_cpu_tuned_step_computes_what_xla_defaults_compute(smoke_data):
    """dgcmjax.network.xla_cpu only changes which kernels XLA runs: the loss and its gradient,
    compiled with and without its options, agree to float32 rounding.

    Compared before the optimizer: Adam divides each gradient by its own running scale, so a
    rounding difference in a near-zero gradient would become a whole update's difference in the
    parameters. Kernels sum in different orders (and differ between CPUs), so each gradient leaf
    may differ by rounding relative to its own scale: a float32 sum of n terms is exact to about
    sqrt(n) * 1.2e-7 of their magnitude typically, n * 1.2e-7 at worst; the smoke network's
    largest sums (a 3x3 kernel's gradient over 16 crops of 32 x 32 pixels, n ~ 1.5e5) give a
    typical 5e-5 and a bound of 2e-2, so 1e-3 of the leaf's largest entry. A wrong kernel (a
    flipped or transposed filter, a misplaced tap) moves gradients by their own size.
    """
    import functools

    import jax

    from dgcmjax.network import xla_cpu
    from dgcmjax.training import train_step
    from dgcmjax.training.batches import PairSampler
    from render.dataset import open_dataset

    config = smoke(smoke_data)
    ds = open_dataset(smoke_data)
    sampler = PairSampler(ds, range(len(ds.object_ids)), 8, 8, seed=0)
    batch = train_step.shard_batch(sampler.batch(0).arrays(), train_step.device_mesh(1))
    graphdef, _, state, _ = train_step.build(config)
    loss_fn = functools.partial(train_step.loss_and_metrics, graphdef)
    results = []
    for tuned in (True, False):
        grad_fn = xla_cpu.jit(jax.value_and_grad(loss_fn, has_aux=True), cpu_tuned=tuned)
        (loss, _), grads = grad_fn(state["params"], state["batch_stats"], batch)
        results.append((float(loss), [np.asarray(g) for g in jax.tree.leaves(grads)]))
    assert set(xla_cpu.compiler_options()) <= {xla_cpu.OPTION}
    (loss_a, grads_a), (loss_b, grads_b) = results
    assert loss_a == pytest.approx(loss_b, rel=1e-5)
    assert len(grads_a) == len(grads_b) > 0
    for a, b in zip(grads_a, grads_b, strict=True):
        scale = max(float(np.abs(a).max()), float(np.abs(b).max()))
        assert float(np.abs(a - b).max()) <= 1e-3 * scale


def layer_flops(config, batch) -> float:
    """Multiply-add FLOPs of a training step counted from the smoke network's own layers: each
    convolution, transposed convolution and dense layer called on ``batch`` (shapes recorded
    as the forward pass runs) costs 2 * N * H_out * W_out * k^2 * Cin * Cout (a dense layer
    2 * N * Cin * Cout), and the step runs it three times (forward, the input's gradient, the
    kernel's), twice for the first convolutions on the normals and VD-NOC images, whose input
    gradient nobody needs. A transposed convolution is counted as it runs (dgcmjax.network.conv
    .SubpixelConvTranspose): a stride-1 convolution of the undilated input with
    D = ceil(k / s) taps and s^2 * Cout outputs."""
    import jax
    from flax import nnx

    from dgcmjax.network import conv
    from dgcmjax.network.flax_model import DGCMNet
    from dgcmjax.training import train_step

    calls = []

    def recording(cls, kind):
        original = cls.__call__

        def call(self, x):
            y = original(self, x)
            calls.append((kind, self.kernel.shape, x.shape, y.shape))
            return y

        return original, call

    patched = [(conv.Conv, "conv"), (conv.SubpixelConvTranspose, "up"), (nnx.Linear, "dense")]
    originals = []
    for cls, kind in patched:
        original, call = recording(cls, kind)
        originals.append(original)
        cls.__call__ = call
    try:  # shapes only: an abstract model traced on the batch's shapes
        cfg = train_step.model_config(config)
        graphdef, abstract = nnx.split(nnx.eval_shape(lambda: DGCMNet(cfg, rngs=nnx.Rngs(0))))
        shapes = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in batch.items()}
        jax.eval_shape(lambda s, b: train_step.forward(nnx.merge(graphdef, s), b), abstract, shapes)
    finally:
        for (cls, _), original in zip(patched, originals, strict=True):
            cls.__call__ = original
    total = 0.0
    for kind, kernel, x, y in calls:
        if kind == "dense":
            cin, cout = kernel
            flops = 2.0 * x[0] * cin * cout
        elif kind == "conv":
            k, _, cin, cout = kernel
            flops = 2.0 * y[0] * y[1] * y[2] * k * k * cin * cout
        else:
            k, _, cin, cout = kernel
            s = y[1] // x[1]
            D = -(-k // s)
            flops = 2.0 * x[0] * x[1] * x[2] * D * D * cin * s * s * cout
        total += (2 if kind == "conv" and cin == 3 else 3) * flops
    assert {kind for kind, *_ in calls} == {"conv", "up", "dense"}, calls
    return total


def test_bench_reports_the_issue_figures_as_medians_of_alternating_rounds(smoke_data, tmp_path):
    """The bench measures the step's FLOPs (XLA's cost analysis of the lowered step): they
    agree with the network's layers counted by hand (layer_flops) within 2 % (0.9992 of it
    measured: what the hand count leaves out, batch norm, activations, the losses and Adam, is
    a few FLOPs an activation or parameter against ~2 * 9 * C a convolution output), so a step
    that lost or doubled a layer, a count of the wrong batch or a cost analysis of the wrong
    module would not pass. Then the report's figures follow from its rounds."""
    from dgcmjax.training import throughput
    from dgcmjax.training.batches import PairSampler
    from render.dataset import open_dataset

    config = smoke(smoke_data)
    report = throughput.run(config, steps=1, workdir=tmp_path, rounds=3)
    pairs = report["config"]["pairs_per_batch"]
    ds = open_dataset(smoke_data)
    sampler = PairSampler(
        ds, range(len(ds.object_ids)), config.batch_positive, config.batch_negative, seed=0
    )
    counted = layer_flops(config, sampler.batch(0).arrays())
    assert report["step_flops"] == pytest.approx(counted, rel=0.02), report["step_flops"] / counted
    assert report["devices"] >= 1 and len(report["rounds"]) == 3
    for r in report["rounds"]:
        assert r["achieved_gflops"] == pytest.approx(
            report["step_flops"] * r["pairs_per_s"] / pairs / 1e9
        )
        assert r["roofline_fraction"] == pytest.approx(r["achieved_gflops"] / r["matmul_gflops"])
    for key in ("pairs_per_s", "achieved_gflops", "matmul_gflops", "roofline_fraction"):
        assert report[key] == pytest.approx(np.median([r[key] for r in report["rounds"]]))
    assert report["loader_vs_step"] == pytest.approx(
        report["loader_pairs_per_s_workers"] / report["pairs_per_s"]
    )
    assert report["loader_workers_speedup"] == pytest.approx(
        report["loader_pairs_per_s_workers"] / report["loader_pairs_per_s"]
    )
    assert report["gflop_per_pair"] == pytest.approx(report["step_flops"] / pairs / 1e9)
    assert report["pairs_per_s_xla_defaults"] > 0 and report["matmul_gflops"] > 1


def test_input_noise_is_gaussian_on_object_pixels_only(smoke_data):
    from dgcmjax.training.batches import AugmentConfig, PairSampler
    from render.dataset import open_dataset

    ds = open_dataset(smoke_data)
    sampler = PairSampler(ds, range(len(ds.object_ids)), 8, 8, 0, AugmentConfig(0.0, 0.01))
    batch = sampler.batch(3)
    on, off = [], []
    for n, (i, e) in enumerate(batch.sources[:8]):
        image_i, image_e = ds[int(i)], ds[int(e)]
        for got, clean, mask in (
            (batch.normals_i[n], image_i["normals"], image_i["mask"]),
            (batch.normals_e[n], image_e["normals"], image_e["mask"]),
            (batch.vdnoc_e[n], image_e["vdnoc"], image_e["mask"]),
        ):
            on.append((got - clean)[mask])
            off.append((got - clean)[~mask])
        assert np.array_equal(batch.mask_i[n], image_i["mask"])  # nothing occluded
    on, off = np.concatenate(on), np.concatenate(off)
    assert (off == 0).all()
    assert abs(on.mean()) < 1e-3 and 0.0095 < on.std() < 0.0105  # > 20k samples


def test_resumed_run_follows_the_uninterrupted_trajectory(smoke_data, tmp_path):
    def run(workdir, steps):
        config = smoke(
            smoke_data,
            f"--config.steps={steps}",
            "--config.checkpoint_every=6",
            "--config.log_every=2",
            "--config.eval_every=6",
        )
        train(config, workdir, show_progress=False)

    straight, resumed = tmp_path / "straight", tmp_path / "resumed"
    run(straight, 12)
    run(resumed, 6)  # stops at step 6 with a checkpoint...
    run(resumed, 12)  # ...and the next call resumes from it
    a, b = read_metrics(straight), read_metrics(resumed)
    assert sorted(a) == sorted(b) == [2, 4, 6, 8, 10, 12]
    for step in a:
        np.testing.assert_allclose(a[step]["train/loss"], b[step]["train/loss"], rtol=1e-5)
    # The event files read back with TensorBoard's own reader.
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(straight / "tb"), size_guidance={"images": 4}).Reload()
    tags = events.Tags()
    for tag in (
        "train/loss",
        "train/loss_metric",
        "train/loss_3d",
        "train/learning_rate",
        "train/pairs_per_s",
        "train/distance_positive",
        "train/distance_negative",
        "heldout/retrieval_accuracy",
        "heldout/vdnoc_error",
    ):
        assert tag in tags["scalars"], tag
    assert [e.step for e in events.Scalars("train/loss")] == [2, 4, 6, 8, 10, 12]
    assert "heldout/vdnoc_true_vs_predicted" in tags["images"]
    # Export: one npz with every weight of the final checkpoint and the network's config.
    import orbax.checkpoint as ocp

    from dgcmjax.training.export import export

    path = export(straight, tmp_path / "model.npz")
    with np.load(path) as z:
        stored = {k: z[k] for k in z.files}
    assert json.loads(str(stored["model_config"]))["crop_size"] == 64 and stored["step"] == 12
    with ocp.CheckpointManager(straight / "checkpoints") as manager:
        restored = manager.restore(12)
    kernel = np.asarray(
        restored["params"]["geometry"]["stem"]["kernel"]["value"]
        if isinstance(restored["params"]["geometry"]["stem"]["kernel"], dict)
        else restored["params"]["geometry"]["stem"]["kernel"]
    )
    np.testing.assert_array_equal(stored["params/geometry/stem/kernel"], kernel)
    assert any(k.startswith("batch_stats/") for k in stored)


@pytest.mark.parametrize(
    "path", sorted((REPO / "configs" / "train").glob("[!_]*.py")), ids=lambda p: p.stem
)
def test_every_training_config_names_data_its_model_can_take(path):
    data = data_config_of(load_config(path, []))
    check_config(data)  # raises ConfigError on a field it cannot render


def test_a_model_and_data_of_other_crop_sizes_are_refused():
    with pytest.raises(TrainingError, match="64 px crops but the model takes 128 px"):
        data_config_of(load_config(SMOKE, ["--config.model.crop_size=128"]))


def test_another_config_in_a_workdir_is_refused(smoke_data, tmp_path):
    train(
        smoke(smoke_data, "--config.steps=2", "--config.log_every=1"), tmp_path, show_progress=False
    )
    with pytest.raises(TrainingError, match="model"):
        train(
            smoke(smoke_data, "--config.steps=2", "--config.model.width=0.25"),
            tmp_path,
            show_progress=False,
        )


def test_divergence_stops_with_a_clear_message_and_keeps_the_checkpoint(smoke_data, tmp_path):
    """At a learning rate of 1e12 the loss goes non-finite within a few steps. With a checkpoint
    and a log line every step, the rule keeps the last finite checkpoint: the newest one is the
    step before the first non-finite loss (none is written at or after it), every loss logged
    up to it is finite, its parameters are finite, and the message names that step."""
    import re

    import jax
    import orbax.checkpoint as ocp

    with pytest.raises(TrainingError, match="diverged") as raised:
        train(
            smoke(
                smoke_data,
                "--config.steps=30",
                "--config.log_every=1",
                "--config.checkpoint_every=1",
                "--config.lr=1e12",
            ),
            tmp_path,
            show_progress=False,
        )
    message = str(raised.value)
    diverged = int(re.search(r"the loss became \S+ at step (\d+)", message).group(1))
    steps = sorted(int(p.name) for p in (tmp_path / "checkpoints").iterdir() if p.name.isdigit())
    assert steps, "the last good checkpoint is kept"
    assert steps[-1] == diverged - 1, (steps, diverged)
    assert f"the last good checkpoint (step {diverged - 1}) is kept" in message
    logged = read_metrics(tmp_path)
    assert sorted(logged) == list(range(1, diverged))
    assert all(np.isfinite(row["train/loss"]) for row in logged.values())
    with ocp.CheckpointManager(tmp_path / "checkpoints") as manager:
        restored = manager.restore(steps[-1])
    params = [np.asarray(x) for x in jax.tree.leaves(restored["params"])]
    assert params and all(np.isfinite(x).all() for x in params)


DEVICES_SCRIPT = r"""
import os
flags = os.environ.get("XLA_FLAGS", "")  # the suite's own flags, kept
os.environ["XLA_FLAGS"] = flags + " --xla_force_host_platform_device_count=8"
import functools, sys
import jax, numpy as np
from configs.loader import load_config
from dgcmjax.training import train_step
from dgcmjax.training.batches import PairSampler
from render.dataset import open_dataset
cfg = load_config(sys.argv[1], ["--config.data.dir=" + sys.argv[2]])
ds = open_dataset(sys.argv[2])
sampler = PairSampler(ds, range(len(ds.object_ids)), 8, 8, seed=0)
batches = [sampler.batch(k).arrays() for k in range(3)]
# The loss, gradients and batch statistics of a batch, the global batch sharded over 1 and over
# 8 devices (XLA sums each device's share, then all-reduces), compared before Adam.
results = {}
for n in (1, 8):
    mesh = train_step.device_mesh(n)
    graphdef, _, state, _ = train_step.build(cfg)
    state = jax.device_put(state, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))
    loss_fn = functools.partial(train_step.loss_and_metrics, graphdef)
    value_and_grad = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))
    (loss, (_, stats)), grads = value_and_grad(
        state["params"], state["batch_stats"], train_step.shard_batch(batches[0], mesh)
    )
    results[n] = (float(loss), jax.device_get(jax.tree.leaves(grads) + jax.tree.leaves(stats)))
(loss_1, leaves_1), (loss_8, leaves_8) = results[1], results[8]
assert abs(loss_1 - loss_8) <= 1e-5 * abs(loss_1), (loss_1, loss_8)
worst = 0.0
for a, b in zip(leaves_1, leaves_8, strict=True):
    scale = max(float(np.abs(a).max()), float(np.abs(b).max()))
    worst = max(worst, float(np.abs(a - b).max()) / max(scale, 1e-30))
print("max_grad_diff_over_leaf_scale", worst)
assert worst <= 1e-3, worst
# The jitted step on 8 devices compiles once for every batch.
mesh = train_step.device_mesh(8)
replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
graphdef, _, state, optimizer = train_step.build(cfg)
step = train_step.make_step(graphdef, optimizer, mesh)
state = jax.device_put(state, replicated)
for b in batches:
    state, metrics = step(state, train_step.shard_batch(b, mesh))
assert step._cache_size() == 1, step._cache_size()
assert np.isfinite(float(metrics["loss"]))
# The shard_map (pmap-style) step with lax.pmean runs on 8 devices and keeps replicas equal.
graphdef, _, state, optimizer = train_step.build(cfg)
sharded = train_step.make_sharded_step(graphdef, optimizer, mesh)
state = jax.device_put(state, replicated)
for b in batches:
    state, metrics = sharded(state, train_step.shard_batch(b, mesh))
assert np.isfinite(float(metrics["loss"]))
# Every leaf of the state (parameters, batch statistics, Adam moments, step) holds the same
# bits on all 8 devices: out_specs P() only claims replication, a reduction left out (of the
# gradients, of the batch statistics) leaves each device its own shard's values.
leaves = jax.tree_util.tree_leaves_with_path(state)
assert leaves
for path, leaf in leaves:
    shards = [np.asarray(s.data) for s in leaf.addressable_shards]
    assert len(shards) == 8, (jax.tree_util.keystr(path), len(shards))
    for k, other in enumerate(shards[1:], 1):
        assert np.array_equal(shards[0], other), ("replicas differ", jax.tree_util.keystr(path), k)
print("sharded_replicas_equal", len(leaves))
try:
    train_step.shard_batch({"x": np.zeros((6, 2))}, mesh)
except train_step.TrainingError as err:
    assert "divide" in str(err)
else:
    raise AssertionError("an uneven batch must be refused")
print("ok")
"""


def test_one_and_eight_devices_compute_the_same_gradients(smoke_data):
    """The data-parallel step on 8 fake devices computes the 1-device step: a batch's loss,
    gradients and batch statistics agree before Adam to float32 rounding (1e-3 of each leaf's
    largest entry, derived in test_the_cpu_tuned_step_computes_what_xla_defaults_compute: here
    too only the summation order differs), and the step compiles once.

    Parameters after Adam are not compared: Adam divides each gradient by its own running scale,
    so a rounding difference that flips a near-zero gradient moves that parameter by a whole
    step (measured 9.8e-4 after three steps at a learning rate of 1e-3, where this test allowed
    1e-4 absolute before: it held only on machines where no such gradient flipped).
    """
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    result = subprocess.run(
        [sys.executable, "-c", DEVICES_SCRIPT, str(SMOKE), str(smoke_data)],
        capture_output=True,
        text=True,
        env=env,
        cwd=REPO,
        timeout=600,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "ok" in result.stdout and "sharded_replicas_equal" in result.stdout


UNEVEN_SCRIPT = r"""
import os
flags = os.environ.get("XLA_FLAGS", "")  # the suite's own flags, kept
os.environ["XLA_FLAGS"] = flags + " --xla_force_host_platform_device_count=3"
import json, sys
from pathlib import Path
from dgcmjax.commands import train
smoke, fresh, stale = sys.argv[1:4]
# 8 + 8 pairs over 3 devices: refused before the absent dataset is generated or anything compiles.
code = train.main(["--config", smoke, "--workdir", fresh, f"--config.data.dir={fresh}/data"])
print("uneven", code, Path(fresh, "data").exists(), Path(fresh, "config.json").exists())
# A workdir holding another config's config.json but no checkpoint is not refused as one that
# "holds checkpoints": the new config (9 + 9 pairs) passes the workdir check and is written, and
# the run stops at the next check (96 px crops of a 64 px dataset, before any data or model).
Path(stale).mkdir()
Path(stale, "config.json").write_text(json.dumps({"batch_positive": 8, "batch_negative": 8}))
flags = ["--config.batch_positive=9", "--config.batch_negative=9", "--config.model.crop_size=96"]
code = train.main(["--config", smoke, "--workdir", stale, f"--config.data.dir={stale}/data", *flags])
print("stale", code, json.loads(Path(stale, "config.json").read_text())["batch_positive"])
"""


def test_a_batch_that_does_not_divide_over_the_devices_fails_first(tmp_path):
    """On 3 devices, 8 + 8 pairs are refused (exit 2, one message) before the
    dataset is generated or the step compiled, and nothing is written to the workdir; a workdir
    whose config.json has no checkpoint behind it is taken over by another config instead of
    being refused as one that "holds checkpoints"."""
    env = {**os.environ, "PYTHONPATH": str(REPO), "DGCMJAX_ALLOCATOR": "system"}
    fresh, stale = tmp_path / "fresh", tmp_path / "stale"
    result = subprocess.run(
        [sys.executable, "-c", UNEVEN_SCRIPT, str(SMOKE), str(fresh), str(stale)],
        capture_output=True,
        text=True,
        env=env,
        cwd=REPO,
        timeout=300,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    lines, err = result.stdout.splitlines(), result.stderr
    assert "uneven 2 False False" in lines, result.stdout + err
    assert "config.batch_positive = 8 pairs do not divide over 3 devices" in err
    assert "stale 2 9" in lines, result.stdout + err
    assert "renders 64 px crops but the model takes 96 px" in err
    assert "Traceback" not in err and "holds checkpoints" not in err


def test_an_unknown_batch_norm_mode_is_refused_before_any_data_is_made(tmp_path):
    config = smoke(tmp_path / "data", "--config.batch_norm_stats=per-device")
    with pytest.raises(TrainingError, match="batch_norm_stats = 'per-device' is not one of"):
        train(config, tmp_path / "run", show_progress=False)
    assert not (tmp_path / "data").exists()
