"""Training throughput, measured (a benchmark, not a test; :mod:`dgcmjax.training.throughput`).

    python -m dgcmjax.commands.bench_train --config configs/train/small.py --json bench.json [--steps 10] [--rounds 3]

Prints and writes ``pairs_per_s`` (jitted train steps, after compilation, with
:mod:`dgcmjax.network.xla_cpu`'s ``xla_options``; ``pairs_per_s_xla_defaults``: the same steps compiled
with XLA's defaults, in the same run), ``step_flops`` (XLA's cost analysis of one step),
``achieved_gflops``, ``matmul_gflops`` (a 2048^3 float32 matmul in the same run),
``roofline_fraction`` (achieved / matmul), ``loader_pairs_per_s`` (the pair pipeline alone, one
worker process, after its first batch: start-up and opening the shards are not counted),
``loader_pairs_per_s_workers`` at ``--loader-workers W`` processes (default 2) and their ratio
``loader_workers_speedup``, and ``devices``. The device pipeline
(:mod:`dgcmjax.training.device_pipeline`): ``device_pipeline_pairs_per_s`` (its batches alone),
``pairs_per_s_device_pipeline`` (the step fed by it), ``device_pipeline_vs_staged`` (that step's
rate over the staged step's), ``input_headroom`` (the pipeline's pairs/s over the fed step's),
``device_pipeline_vs_loader`` (over the one-worker host loader's) and
``device_view_bytes_per_device``. ``--loader-only`` measures the loader alone (no
network is compiled: quick at 128 px). The config's dataset is
generated first if absent. ``allocator``: ``jemalloc`` or ``system``; run as a command, the
bench re-executes itself under jemalloc when installed (:mod:`dgcmjax.training.allocator`;
``DGCMJAX_ALLOCATOR=system`` for the system allocator's figures). ``peak_rss_gb``: the process's
peak resident memory (GiB). On an accelerator of a known kind, ``mfu_vs_peak`` is the model
FLOPs utilisation against its dense bfloat16 peak (``peak_bf16_tflops``); the matmul runs in
``config.compute_dtype``.

A shared machine's speed drifts within a run, so the tuned steps and the matmul are timed in
``rounds`` alternating rounds (``steps`` steps, then the matmul): each round's fraction compares
the two at the same moment. The figures are the medians over rounds (``pairs_per_s``,
``matmul_gflops``, ``achieved_gflops``, and ``roofline_fraction``, the median of the rounds'
fractions); ``rounds`` lists every round's own.

``--processes N`` measures instead 1 process x N devices against N processes x 1 device on
127.0.0.1, the same global batch (:mod:`dgcmjax.training.throughput_processes`):
``processes_N_over_1`` (the ratio of pairs/s), ``collectives`` (counts by kind in the compiled
step of the N-process run), ``independent_N_over_1`` (N single-device processes with 1/N of the
batch each, timed over one window and never communicating: the ratio no collective could beat
on these cores) and each run's figures.
"""

from __future__ import annotations

import contextlib
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

from configs.loader import config_command_line, load_config
from dgcmjax.training import allocator
from dgcmjax.training.loop import ensure_dataset
from dgcmjax.training.throughput import run
from dgcmjax.training.throughput_processes import compare


def main(argv: list[str] | None = None) -> int:
    parser, rest, overrides = config_command_line(
        "python -m dgcmjax.commands.bench_train", __doc__, argv
    )
    parser.add_argument("--json", default=None)
    parser.add_argument("--steps", type=int, default=10, help="timed steps a round")
    parser.add_argument(
        "--rounds", type=int, default=3, help="alternating rounds of steps and matmul (median)"
    )
    parser.add_argument(
        "--workdir",
        default=None,
        help="where <workdir>/data lives (default: a temporary directory, removed after)",
    )
    parser.add_argument(
        "--loader-workers", type=int, default=2, help="loader processes to compare with one"
    )
    parser.add_argument("--loader-only", action="store_true", help="measure the loader alone")
    parser.add_argument(
        "--processes",
        type=int,
        default=None,
        help="instead: 1 process x N devices against N processes x 1 device (127.0.0.1)",
    )
    args = parser.parse_args(rest)
    config = load_config(args.config, overrides)
    if args.steps < 1 or args.rounds < 1 or args.loader_workers < 1:
        parser.error("--steps, --rounds and --loader-workers must be at least 1")
    if args.processes is not None and args.processes < 2:
        parser.error("--processes must be at least 2")
    with contextlib.ExitStack() as stack:  # a temporary workdir goes when the bench ends
        workdir = Path(
            args.workdir or stack.enter_context(tempfile.TemporaryDirectory(prefix="dgcm-bench-"))
        )
        if args.processes is not None:
            data = ensure_dataset(config, workdir).root
            report = compare(str(args.config), data, args.steps, args.processes, overrides)
        else:
            report = run(
                config, args.steps, workdir, args.rounds, args.loader_workers, args.loader_only
            )
    text = json.dumps(report, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    allocator.exec_with_jemalloc()
    np.set_printoptions(precision=3)
    raise SystemExit(main(sys.argv[1:]))
