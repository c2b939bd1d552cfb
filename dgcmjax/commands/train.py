"""Train DGCM-Net from a config file.

    python train.py --config configs/train/smoke.py --workdir runs/smoke [--config.<field>=<value>]
    python train.py ... --coordinator HOST:PORT --num-processes N --process-id K   (one per host)
        [--bind HOST:PORT] [--init-timeout S] [--peer-timeout S]
    dgcm-train ...            (the same, installed)

Generates the config's dataset first when it is absent; resumes from the workdir's latest
checkpoint when there is one (:mod:`dgcmjax.training.loop`). Runs under jemalloc when it is
installed (:mod:`dgcmjax.training.allocator`). Several processes (hosts) train one model with
the coordinator flags, or under Slurm's ``srun`` without them (:mod:`dgcmjax.training.distributed`):
process 0 listens on the --coordinator address only (or --bind), and each process ends in one
line when another is lost (:mod:`dgcmjax.training.supervisor`).
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import argparse

    import ml_collections

    from dgcmjax.training.distributed import Processes


def one_line(error: BaseException) -> str:
    """``error``'s message on one line (a message quoting a file's text can hold newlines)."""
    return " ".join(str(error).split())


def main(argv: list[str] | None = None) -> int:
    """Train; 2 with one message on a bad config, a refused workdir, a tampered dataset or
    processes started differently, 1 when the machine fails the work (a full disk while
    generating the data, loader workers that keep dying, another process of the run lost)."""
    if argv is None:
        from dgcmjax.training import allocator

        allocator.exec_with_jemalloc()  # before JAX is imported: a command line, not a library call

    from configs.loader import ConfigError, config_command_line, config_to_json, load_config
    from dgcmjax.training import distributed

    parser, rest, overrides = config_command_line("python train.py", __doc__, argv)
    parser.add_argument("--workdir", required=True, help="run directory (resumed if it exists)")
    parser.add_argument("--coordinator", default=None, help="HOST:PORT of process 0")
    parser.add_argument("--num-processes", type=int, default=None, help="processes in the run")
    parser.add_argument("--process-id", type=int, default=None, help="this process, 0..N-1")
    parser.add_argument(
        "--bind",
        default=None,
        metavar="HOST:PORT",
        help="where process 0's coordinator listens (default: the --coordinator address)",
    )
    parser.add_argument(
        "--init-timeout",
        type=float,
        default=distributed.DEFAULT_INIT_TIMEOUT_S,
        help="seconds for every process to join (default %(default)g)",
    )
    parser.add_argument(
        "--peer-timeout",
        type=float,
        default=distributed.DEFAULT_PEER_TIMEOUT_S,
        help="seconds without a heartbeat before a process counts as lost, which ends every "
        "process of the run (default %(default)g)",
    )
    args = parser.parse_args(rest)
    timeouts = {"init_timeout_s": args.init_timeout, "peer_timeout_s": args.peer_timeout}
    try:
        plan = distributed.planned(
            args.coordinator, args.num_processes, args.process_id, bind=args.bind, **timeouts
        )
        config = load_config(args.config, overrides)
    except (ConfigError, distributed.DistributedError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if plan.count > 1 and argv is None:  # the runtime's fatal ends become one line
        from dgcmjax.training import supervisor

        supervisor.supervise(
            supervisor.RunContext(
                plan.label,
                plan.count,
                args.coordinator or "the Slurm job's first node",
                args.init_timeout,
                args.peer_timeout,
            )
        )
    return _train(args, config, timeouts, plan, config_to_json(config))


def _train(
    args: argparse.Namespace,
    config: ml_collections.ConfigDict,
    timeouts: dict[str, float],
    plan: Processes,
    config_json: str,
) -> int:
    """Join the other processes, train, and say in one line what stopped it (see ``main``)."""
    from configs.loader import ConfigError
    from dgcmjax.training import distributed
    from dgcmjax.training.loader import LoaderError
    from dgcmjax.training.loop import train
    from dgcmjax.training.train_step import TrainingError
    from render.manifest import DatasetError, DatasetWriteError
    from render.shards import ShardError

    try:
        # Before anything asks JAX for its devices: they are every process's once joined.
        processes = distributed.initialize(
            args.coordinator,
            args.num_processes,
            args.process_id,
            bind=args.bind,
            identity={"config": distributed.config_fingerprint(config_json)},
            **timeouts,
        )
        summary = train(config, args.workdir, processes=processes)
    except (DatasetWriteError, LoaderError) as err:  # the machine failed the work
        return _failed(plan, str(err), 1)
    except distributed.PeerMismatch as err:  # every process says so before any leaves
        return _failed(plan, str(err), 2, lambda: distributed.leave(plan, args.init_timeout))
    except (ConfigError, distributed.DistributedError, TrainingError) as err:
        return _failed(plan, str(err), 2)
    except (DatasetError, ShardError) as err:  # a tampered or foreign dataset: names the fix
        return _failed(plan, one_line(err), 2)
    except Exception as err:
        if plan.count == 1 or type(err).__name__ != "JaxRuntimeError":
            raise
        return _lost_peer(plan, err, args.peer_timeout)
    if processes.is_main:
        print(json.dumps(summary, indent=1))
    return 0


def _failed(
    plan: Processes, message: str, code: int, then: Callable[[], None] | None = None
) -> int:
    """Print ``error: message`` and return ``code``; in a multi-process run, end the process
    now instead (its exit is what tells the others, and JAX's exit handlers would wait for them,
    then abort), after ``then``."""
    where = f"{plan.label}: " if plan.count > 1 else ""
    print(f"error: {where}{message}", file=sys.stderr)
    if plan.count > 1:
        sys.stdout.flush()
        sys.stderr.flush()
        if then is not None:
            then()
        os._exit(code)
    return code


def _lost_peer(plan: Processes, error: Exception, peer_timeout_s: float) -> int:
    """A collective failed in a multi-process run: another process ended, or cannot be reached.
    The runtime names it once its heartbeats stop (after ``peer_timeout_s``) and ends this
    process, which the supervisor reports; should it not, say what failed."""
    time.sleep(peer_timeout_s + 10)
    first = one_line(error)[:300]
    return _failed(
        plan,
        f"a collective with the other processes failed ({first}): another process ended or "
        "cannot be reached; its own output says why",
        1,
    )


if __name__ == "__main__":
    raise SystemExit(main())
