"""Training throughput, measured (a benchmark, not a test).

    python -m dgcmjax.bench --config configs/train/small.py --json bench.json [--steps 10]

Prints and writes ``pairs_per_s`` (jitted train steps, after compilation, with
:mod:`dgcmjax.xla_cpu`'s ``xla_options``; ``pairs_per_s_xla_defaults``: the same steps compiled
with XLA's defaults, in the same run), ``step_flops`` (XLA's cost analysis of one step),
``achieved_gflops``, ``matmul_gflops`` (a 2048^3 float32 matmul in the same run),
``roofline_fraction`` (achieved / matmul), ``loader_pairs_per_s`` (the pair pipeline alone, one
thread, after a first batch that opens the shards) and ``devices``. The config's dataset is
generated first if absent.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from dgcmjax import training, xla_cpu
from dgcmjax.config import config_command_line, load_config
from dgcmjax.input_pipeline import AugmentConfig, PairSampler
from dgcmjax.trainer import ensure_dataset, split_objects


def matmul_gflops(n: int = 2048, repeats: int = 10) -> float:
    a = jnp.ones((n, n), jnp.float32)
    f = jax.jit(lambda x: x @ x)
    f(a).block_until_ready()
    t = time.perf_counter()
    for _ in range(repeats):
        out = f(a)
    out.block_until_ready()
    return 2 * n**3 * repeats / (time.perf_counter() - t) / 1e9


def step_seconds(
    config, mesh: jax.sharding.Mesh, device_batches: list, cpu_tuned: bool
) -> tuple[float, float]:
    """(seconds a step, XLA's FLOP count of a step) of the train step over ``device_batches``
    (the first one warms up), compiled with or without :mod:`dgcmjax.xla_cpu`'s options."""
    graphdef, _, state, optimizer = training.build(config)
    step = training.make_step(graphdef, optimizer, mesh, cpu_tuned=cpu_tuned)
    state = jax.device_put(state, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))
    cost = step.lower(state, device_batches[0]).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list | tuple) else cost
    state, metrics = step(state, device_batches[0])  # warm
    jax.block_until_ready(metrics)
    t = time.perf_counter()
    for b in device_batches[1:]:
        state, metrics = step(state, b)
    jax.block_until_ready(metrics)
    return (time.perf_counter() - t) / (len(device_batches) - 1), float(cost["flops"])


def run(config, steps: int, workdir: Path) -> dict:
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
    batches = [sampler.batch(0)]  # opens the shards
    t = time.perf_counter()
    batches += [sampler.batch(k) for k in range(1, steps + 1)]
    loader = pairs * steps / (time.perf_counter() - t)
    mesh = training.device_mesh()
    device_batches = [training.shard_batch(b.arrays(), mesh) for b in batches]
    seconds, flops = step_seconds(config, mesh, device_batches, cpu_tuned=True)
    default_seconds, _ = step_seconds(config, mesh, device_batches, cpu_tuned=False)
    achieved = flops / seconds / 1e9
    peak = matmul_gflops()
    return {
        "config": {
            "crop_size": config.model.crop_size,
            "width": config.model.width,
            "resnet_blocks": list(config.model.resnet_blocks),
            "pairs_per_batch": pairs,
        },
        "devices": len(jax.devices()),
        "device_kind": jax.devices()[0].device_kind,
        "pairs_per_s": pairs / seconds,
        "xla_options": xla_cpu.compiler_options(),
        "pairs_per_s_xla_defaults": pairs / default_seconds,
        "step_seconds": seconds,
        "step_flops": flops,
        "gflop_per_pair": flops / pairs / 1e9,
        "achieved_gflops": achieved,
        "matmul_gflops": peak,
        "roofline_fraction": achieved / peak,
        "loader_pairs_per_s": loader,
        "loader_vs_step": loader / (pairs / seconds),
    }


def main(argv: list[str] | None = None) -> int:
    parser, rest, overrides = config_command_line("python -m dgcmjax.bench", __doc__, argv)
    parser.add_argument("--json", default=None)
    parser.add_argument("--steps", type=int, default=10, help="timed steps after compilation")
    parser.add_argument("--workdir", default=None, help="where <workdir>/data lives (temp)")
    args = parser.parse_args(rest)
    config = load_config(args.config, overrides)
    workdir = Path(args.workdir or tempfile.mkdtemp(prefix="dgcm-bench-"))
    report = run(config, args.steps, workdir)
    text = json.dumps(report, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    raise SystemExit(main(sys.argv[1:]))
