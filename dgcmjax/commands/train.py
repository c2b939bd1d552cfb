"""Train DGCM-Net from a config file.

    python train.py --config configs/train/smoke.py --workdir runs/smoke [--config.<field>=<value>]
    python train.py ... --coordinator HOST:PORT --num-processes N --process-id K   (one per host)
    dgcm-train ...            (the same, installed)

Generates the config's dataset first when it is absent; resumes from the workdir's latest
checkpoint when there is one (:mod:`dgcmjax.training.loop`). Runs under jemalloc when it is
installed (:mod:`dgcmjax.training.allocator`). Several processes (hosts) train one model with
the coordinator flags, or under Slurm's ``srun`` without them (:mod:`dgcmjax.training.distributed`).
"""

from __future__ import annotations

import json
import sys


def one_line(error: BaseException) -> str:
    """``error``'s message on one line (a message quoting a file's text can hold newlines)."""
    return " ".join(str(error).split())


def main(argv: list[str] | None = None) -> int:
    """Train; 2 with one message on a bad config, a refused workdir or a tampered dataset, 1 when
    the machine fails the work (a full disk while generating the data, loader workers that keep
    dying)."""
    if argv is None:
        from dgcmjax.training import allocator

        allocator.exec_with_jemalloc()  # before JAX is imported: a command line, not a library call

    from configs.loader import ConfigError, config_command_line, load_config
    from dgcmjax.training import distributed
    from dgcmjax.training.loader import LoaderError
    from dgcmjax.training.loop import train
    from dgcmjax.training.train_step import TrainingError
    from render.manifest import DatasetError, DatasetWriteError
    from render.shards import ShardError

    parser, rest, overrides = config_command_line("python train.py", __doc__, argv)
    parser.add_argument("--workdir", required=True, help="run directory (resumed if it exists)")
    parser.add_argument("--coordinator", default=None, help="HOST:PORT of process 0")
    parser.add_argument("--num-processes", type=int, default=None, help="processes in the run")
    parser.add_argument("--process-id", type=int, default=None, help="this process, 0..N-1")
    args = parser.parse_args(rest)
    try:
        config = load_config(args.config, overrides)
        # Before anything asks JAX for its devices: they are every process's once joined.
        processes = distributed.initialize(args.coordinator, args.num_processes, args.process_id)
        summary = train(config, args.workdir, processes=processes)
    except (DatasetWriteError, LoaderError) as err:  # the machine failed the work
        print(f"error: {err}", file=sys.stderr)
        return 1
    except (ConfigError, distributed.DistributedError, TrainingError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except (DatasetError, ShardError) as err:  # a tampered or foreign dataset: names the fix
        print(f"error: {one_line(err)}", file=sys.stderr)
        return 2
    if processes.is_main:
        print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
