"""Training throughput: staged batches, the step fed by the device pipeline, the host loaders.

Figures of :func:`run` (the command, with their definitions: :mod:`dgcmjax.commands.bench_train`).
Every round times the staged step, the device-fed step, the device pipeline alone and a matmul
one after another, so that their ratios compare them at nearly the same moment.
"""

from __future__ import annotations

import resource
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dgcmjax.network import xla_cpu
from dgcmjax.training import allocator, device_pipeline, train_step
from dgcmjax.training.batches import AugmentConfig, PairSampler
from dgcmjax.training.loader import batches as loader_batches
from dgcmjax.training.loop import ensure_dataset, split_objects

#: Dense (no sparsity) bfloat16 peaks of accelerators by device kind, TFLOP/s (vendor sheets).
PEAK_BF16_TFLOPS = {
    "NVIDIA H100 80GB HBM3": 989.4,  # SXM5
    "NVIDIA H100 PCIe": 756.0,
    "NVIDIA H200": 989.4,
}


def peak_bf16_tflops(device_kind: str) -> float | None:
    """The device's dense bfloat16 peak (TFLOP/s), or None for a kind not in the table."""
    if device_kind in PEAK_BF16_TFLOPS:
        return PEAK_BF16_TFLOPS[device_kind]
    matches = [v for k, v in PEAK_BF16_TFLOPS.items() if device_kind.startswith(k)]
    return matches[0] if len(matches) == 1 else None


@jax.jit
def _square(x: jax.Array) -> jax.Array:
    return x @ x


def matmul_gflops(n: int | None = None, repeats: int = 10, dtype: str = "float32") -> float:
    """GFLOP/s of ``repeats`` (n, n) @ (n, n) products in ``dtype`` (compiled once per process
    and shape); n defaults to 2048 on a CPU and 8192 on an accelerator (large enough to near its
    peak)."""
    n = n or (2048 if jax.default_backend() == "cpu" else 8192)
    a = jnp.ones((n, n), dtype)
    _square(a).block_until_ready()
    t = time.perf_counter()
    for _ in range(repeats):
        out = _square(a)
    out.block_until_ready()
    return 2 * n**3 * repeats / (time.perf_counter() - t) / 1e9


def step_flops(lowered: jax.stages.Lowered) -> float:
    """FLOPs of one step by XLA's cost analysis of the lowered (not yet compiled) module: the
    same count on every backend, where a compiled module's may miss custom calls (cuDNN)."""
    cost = lowered.cost_analysis()
    cost = cost[0] if isinstance(cost, list | tuple) else cost
    return float(cost["flops"])


def structural_zero_flops(config) -> float:
    """FLOPs of a training step spent on the zero taps of the decoder's sub-pixel transposed
    convolutions (:class:`dgcmjax.network.conv.SubpixelConvTranspose`): each is a stride-1
    convolution of D x D taps for each of the s^2 output phases, of which k^2 of (s D)^2 are
    the transposed kernel's; forward and the two gradient convolutions count alike (3x)."""
    from flax import nnx

    from dgcmjax.network.conv import subpixel_taps
    from dgcmjax.network.flax_model import DGCMNet

    cfg = train_step.model_config(config)
    model = nnx.eval_shape(lambda: DGCMNet(cfg, rngs=nnx.Rngs(0)))
    side = cfg.crop_size // 32  # the decoder's first input, px
    zero = 0.0
    for level, up in enumerate(model.decoder.ups):
        k, _, cin, cout = up.kernel.shape
        s = up.stride
        D = subpixel_taps(k, s)[0].shape[1]
        h = side * 2**level
        dense = 2.0 * config.batch_positive * h * h * cin * s * s * cout * D * D
        zero += 3 * dense * (1 - k * k / (s * D) ** 2)
    return zero


class TimedStep:
    """The train step of ``config``, compiled with or without :mod:`dgcmjax.network.xla_cpu`'s options,
    with its state, warmed up on ``device_batches[0]``; :meth:`seconds` times the others."""

    def __init__(self, config, mesh: jax.sharding.Mesh, device_batches: list, cpu_tuned: bool):
        graphdef, _, state, optimizer = train_step.build(config)
        self.step = train_step.make_step(
            graphdef, optimizer, mesh, cpu_tuned, train_step.batch_norm_stats(config)
        )
        replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
        self.state = jax.device_put(state, replicated)
        self.batches = device_batches
        self.flops = step_flops(self.step.lower(self.state, device_batches[0]))
        self.state, metrics = self.step(self.state, device_batches[0])
        jax.block_until_ready(metrics)

    def seconds(self) -> float:
        """Mean seconds a step over ``device_batches[1:]`` (the state carries on)."""
        t = time.perf_counter()
        for b in self.batches[1:]:
            self.state, metrics = self.step(self.state, b)
        jax.block_until_ready(metrics)
        return (time.perf_counter() - t) / (len(self.batches) - 1)


class TimedDeviceStep:
    """The train step fed by the device pipeline (:mod:`.device_pipeline`), warmed up;
    :meth:`seconds` times ``steps`` steps of it, and :meth:`pipeline_seconds` the batches alone."""

    def __init__(self, config, mesh: jax.sharding.Mesh, ds, objects: list[int], steps: int):
        plan = device_pipeline.plan_views(config, ds, objects, mesh.devices.size)
        self.views = device_pipeline.put_views(config, ds, plan, 0, mesh)
        graphdef, _, state, optimizer = train_step.build(config)
        self.step = device_pipeline.make_device_step(
            graphdef, optimizer, mesh, self.views, config.seed, train_step.batch_norm_stats(config)
        )
        replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
        self.state = jax.device_put(state, replicated)
        self.state, metrics = self.step(self.state, self.views.arrays)
        jax.block_until_ready(metrics)
        self.build = device_pipeline.make_pipeline_fn(mesh, self.views, config.seed)
        jax.block_until_ready(self.build(self.views.arrays, 0))
        self.steps = steps

    def seconds(self) -> float:
        """Mean seconds a step (pairs built on the devices, then the update)."""
        t = time.perf_counter()
        for _ in range(self.steps):
            self.state, metrics = self.step(self.state, self.views.arrays)
        jax.block_until_ready(metrics)
        return (time.perf_counter() - t) / self.steps

    def pipeline_seconds(self) -> float:
        """Mean seconds a batch of the pipeline alone (no network)."""
        t = time.perf_counter()
        for k in range(self.steps):
            out = self.build(self.views.arrays, k + 1)
        jax.block_until_ready(out)
        return (time.perf_counter() - t) / self.steps


def loader_pairs_per_s(sampler: PairSampler, workers: int, batches: int) -> float:
    """Pairs/s that ``workers`` loader processes deliver over ``batches`` batches, after one
    batch a worker (which pays for starting the processes and opening the shards)."""
    stream = loader_batches(sampler, 0, workers)
    try:
        for _ in range(workers):
            next(stream)
        t = time.perf_counter()
        for _ in range(batches):
            next(stream)
        seconds = time.perf_counter() - t
    finally:
        stream.close()
    return (sampler.positives + sampler.negatives) * batches / seconds


def loader_report(sampler: PairSampler, workers: int, batches: int) -> dict:
    """The loader's figures at one worker process and at ``workers``, each over ``batches``
    batches per worker (so both runs keep every worker busy for the same time)."""
    one = loader_pairs_per_s(sampler, 1, batches)
    many = loader_pairs_per_s(sampler, workers, batches * workers)
    return {
        "loader_pairs_per_s": one,
        "loader_workers": workers,
        "loader_pairs_per_s_workers": many,
        "loader_workers_speedup": many / one,
    }


def run(
    config,
    steps: int,
    workdir: Path,
    rounds: int = 3,
    loader_workers: int = 2,
    loader_only: bool = False,
) -> dict:
    ds = ensure_dataset(config, workdir)
    train_objects, _ = split_objects(ds, config.holdout_per_class)
    sampler = PairSampler(
        ds,
        train_objects,
        config.batch_positive,
        config.batch_negative,
        config.seed,
        AugmentConfig(config.occlusion_max, config.noise_sigma),
    )
    pairs = config.batch_positive + config.batch_negative
    loader = loader_report(sampler, loader_workers, max(8, steps))
    header = {
        "config": {
            "crop_size": config.model.crop_size,
            "width": config.model.width,
            "resnet_blocks": list(config.model.resnet_blocks),
            "pairs_per_batch": pairs,
        },
        "devices": len(jax.devices()),
        "allocator": allocator.loaded_allocator(),
        "device_kind": jax.devices()[0].device_kind,
    }
    if loader_only:
        return {**header, **loader}
    batches = [sampler.batch(k) for k in range(steps + 1)]
    mesh = train_step.device_mesh()
    device_batches = [train_step.shard_batch(b.arrays(), mesh) for b in batches]
    tuned = TimedStep(config, mesh, device_batches, cpu_tuned=True)
    fed = TimedDeviceStep(config, mesh, ds, train_objects, steps)
    if xla_cpu.compiler_options():
        default_seconds = TimedStep(config, mesh, device_batches, cpu_tuned=False).seconds()
    else:  # no CPU options here (an accelerator): XLA's defaults are the tuned step itself
        default_seconds = tuned.seconds()
    timed = []
    for _ in range(rounds):  # each round times all of them at nearly the same moment
        seconds = tuned.seconds()
        fed_seconds = fed.seconds()
        pipeline_seconds = fed.pipeline_seconds()
        achieved = tuned.flops / seconds / 1e9
        peak = matmul_gflops(dtype=config.get("compute_dtype", "float32"))
        timed.append(
            {
                "pairs_per_s": pairs / seconds,
                "pairs_per_s_device_pipeline": pairs / fed_seconds,
                "device_pipeline_pairs_per_s": pairs / pipeline_seconds,
                "device_pipeline_vs_staged": seconds / fed_seconds,
                "input_headroom": fed_seconds / pipeline_seconds,
                "achieved_gflops": achieved,
                "matmul_gflops": peak,
                "roofline_fraction": achieved / peak,
            }
        )
    median = {key: float(np.median([r[key] for r in timed])) for key in timed[0]}
    device_peak = peak_bf16_tflops(jax.devices()[0].device_kind)
    zeros = structural_zero_flops(config)
    useful = (tuned.flops - zeros) / tuned.flops
    return {
        **header,
        "pairs_per_s": median["pairs_per_s"],
        "xla_options": xla_cpu.compiler_options(),
        "pairs_per_s_xla_defaults": pairs / default_seconds,
        "step_seconds": pairs / median["pairs_per_s"],
        "step_flops": tuned.flops,
        "gflop_per_pair": tuned.flops / pairs / 1e9,
        "gflop_per_pair_useful": (tuned.flops - zeros) / pairs / 1e9,
        "achieved_gflops": median["achieved_gflops"],
        "matmul_gflops": median["matmul_gflops"],
        "roofline_fraction": median["roofline_fraction"],
        "compute_dtype": config.get("compute_dtype", "float32"),
        "peak_bf16_tflops": device_peak,
        "mfu_vs_peak": (
            median["achieved_gflops"] / 1e3 / (device_peak * len(jax.devices()))
            if device_peak
            else None
        ),
        "pairs_per_s_device_pipeline": median["pairs_per_s_device_pipeline"],
        "device_pipeline_pairs_per_s": median["device_pipeline_pairs_per_s"],
        "device_pipeline_vs_staged": median["device_pipeline_vs_staged"],
        "input_headroom": median["input_headroom"],
        "device_pipeline_vs_loader": (
            median["device_pipeline_pairs_per_s"] / loader["loader_pairs_per_s"]
        ),
        "device_view_bytes_per_device": fed.views.bytes_per_device,
        "mfu_useful_vs_matmul": median["roofline_fraction"] * useful,
        "mfu_useful_vs_peak": (
            median["achieved_gflops"] * useful / 1e3 / (device_peak * len(jax.devices()))
            if device_peak
            else None
        ),
        "rounds": timed,
        **loader,
        "loader_vs_step": loader["loader_pairs_per_s_workers"] / median["pairs_per_s"],
        "peak_rss_gb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20,
    }
