"""Evaluation: simulated grasp trials, incremental learning, offline accuracy, semantic grasps.

    python evaluate.py trials --config configs/trials/paper.py --method dgcm \\
        --out runs/trials --json trials-dgcm.json [--objects can,mug]
        [--video trial.gif] [--view [--host 127.0.0.1 --port 8080]]
        [--config.<field>=<value> ...]
    python evaluate.py incremental --config configs/trials/paper.py \\
        --out runs/trials --json incremental.json
    python evaluate.py offline --config configs/trials/paper.py \\
        --out runs/trials --json offline.json
    python evaluate.py semantic --config configs/trials/paper.py \\
        --json semantic.json
    python evaluate.py clutter --config configs/trials/clutter.py --method dgcm \\
        --out runs/clutter --json clutter-dgcm.json [--objects can,mug] [--video scene.gif]

Methods: dgcm, antipodal, heightmap, fused (robot/methods.py), or your own function,
``--method PATH.py:FUNCTION`` or ``package.module:FUNCTION`` (robot/user_method.py; the example
examples/own_method.py), named FUNCTION. Trial records are appended to
``OUT/trials-<method>.jsonl`` as they finish; running again resumes. The experience database
(annotated views of non-target instances) is built once in ``OUT/experiences``. ``--view`` then
replays the log's trials (robot, object, chosen grasp, outcome) in the browser until Ctrl-C.
``clutter`` removes objects from pile and packed scenes (robot/clutter/), its episodes appended
to ``OUT/clutter-<method>-<segmentation>.jsonl``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import ml_collections

import configs
from configs.loader import ConfigError, load_config, split_overrides
from dgcmjax.network.bundled import BUNDLED_MODEL, HANDLES_MODEL
from dgcmjax.viewer.server import DEFAULT_HOST, DEFAULT_PORT
from robot.methods import METHODS

PAPER_TRIALS = Path(configs.__file__).parent / "trials" / "paper.py"  # the paper's protocol
CLUTTER_TRIALS = PAPER_TRIALS.with_name("clutter.py")  # the clutter-removal benchmark


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python evaluate.py",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = p.add_subparsers(dest="command", required=True)
    for name in ("trials", "incremental", "offline", "semantic", "clutter"):
        s = sub.add_parser(name)
        clutter = name == "clutter"
        s.add_argument("--config", default=str(CLUTTER_TRIALS if clutter else PAPER_TRIALS))
        if name == "semantic":
            s.add_argument(
                "--model",
                default=str(HANDLES_MODEL),
                help="model file (default: the 128 px model that resolves handles, handles128.npz)",
            )
        else:
            s.add_argument(
                "--model", default=str(BUNDLED_MODEL), help="model file (default: the bundled one)"
            )
        s.add_argument("--out", default="runs/clutter" if clutter else "runs/trials")
        s.add_argument("--json", default=None, help="where to write the summary")
        if clutter:
            s.add_argument("--method", required=True, help="as trials' --method")
            s.add_argument("--objects", default=None, help="class names or PATH:CLASS items")
            s.add_argument("--video", default=None, help="a GIF of the first scene run")
        if name == "trials":
            s.add_argument(
                "--method",
                required=True,
                help=f"{', '.join(METHODS)}, or your own function: PATH.py:FUNCTION or "
                "package.module:FUNCTION (docs/design.md, 'Plugging in your own method')",
            )
            s.add_argument("--objects", default=None, help="class names or PATH:CLASS items")
            s.add_argument("--video", default=None, help="a GIF of the first trial")
            s.add_argument(
                "--log-candidates",
                action="store_true",
                help="write every trial's candidate sets to OUT/candidates-<method>.jsonl",
            )
            s.add_argument(
                "--view",
                action="store_true",
                help="then replay the recorded trials in a 3D view in the browser",
            )
            s.add_argument(
                "--host", default=DEFAULT_HOST, help=f"--view's address ({DEFAULT_HOST})"
            )
            s.add_argument(
                "--port", type=int, default=DEFAULT_PORT, help=f"--view's port ({DEFAULT_PORT})"
            )
    return p


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    rest, overrides = split_overrides(list(argv))
    args = parser().parse_args(rest)
    from robot.experiments.records import transfer_settings

    try:
        config = load_config(args.config, overrides)
        transfer_settings(config)  # a bad value is named before any work is done
    except (ConfigError, ValueError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    if args.command in ("trials", "clutter"):
        try:
            args.method = method_name(args.method)
        except ValueError as error:
            print(f"error: --method {args.method}: {error}", file=sys.stderr)
            return 2
    out = Path(args.out)
    if args.command == "trials" and args.view:
        from dgcmjax.viewer.server import ViewerError, require_viewer

        try:  # before the trials, not after them
            require_viewer(args.host, args.port)
        except ViewerError as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
    try:
        summary = run_command(args, config, out)
    except ValueError as error:  # bad input found in the run (objects, views, model files)
        print(f"error: {error}", file=sys.stderr)
        return 2
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1))
    if args.command == "trials" and args.view:
        return view_trials(Path(summary["records"]), args.host, args.port)
    return 0


def method_name(spec: str) -> str:
    """The name a ``--method`` runs under: a built-in method's, or the function's of
    ``PATH.py:FUNCTION`` / ``package.module:FUNCTION``, loaded and registered for
    :func:`robot.methods.make_method`.

    Raises:
        ValueError: an unknown method, or a function that does not load (the message says why).
    """
    if spec in METHODS:
        return spec
    if ":" not in spec:
        raise ValueError(
            f"unknown method: choose one of {', '.join(METHODS)}, or your own function as "
            "PATH.py:FUNCTION or package.module:FUNCTION"
        )
    from robot.methods import register_method
    from robot.user_method import load_user_method

    return register_method(load_user_method(spec))


def run_command(args: argparse.Namespace, config: ml_collections.ConfigDict, out: Path) -> dict:
    """Run ``args.command`` and print its table; returns its JSON summary."""
    from robot.experiments.incremental import run_incremental
    from robot.experiments.offline import run_offline
    from robot.experiments.records import format_table
    from robot.experiments.semantic import run_semantic
    from robot.experiments.trials import run_trials

    if args.command == "trials":
        summary = run_trials(
            config,
            args.method,
            out,
            args.model,
            args.objects,
            Path(args.video) if args.video else None,
            args.log_candidates,
        )
        print(format_table(summary, args.method))
        print(f"failures: {summary['failures']}; trials per minute: {summary['trials_per_min']}")
    elif args.command == "incremental":
        summary = run_incremental(config, args.model, out)
        print(json.dumps({k: v for k, v in summary.items() if k != "objects"}, indent=1))
    elif args.command == "clutter":
        from robot.clutter.benchmark import check_config, run_clutter
        from robot.clutter.metrics import format_clutter

        summary = run_clutter(
            config,
            args.method,
            out,
            args.model,
            args.objects,
            Path(args.video) if args.video else None,
        )
        print(format_clutter(summary, check_config(config)))
    elif args.command == "offline":
        summary = run_offline(config, args.model, out)
        print(json.dumps(summary["accuracy"], indent=1))
    else:
        summary = run_semantic(config, args.model)
        print(json.dumps(summary, indent=1))
    return summary


def view_trials(log_path: Path, host: str, port: int) -> int:
    """Replay the records of ``log_path`` in the 3D view until Ctrl-C (0), or say why not (2)."""
    from dgcmjax.viewer.server import ViewerError, serve_forever, start_server
    from robot.experiments.records import RecordLog
    from robot.experiments.replay import ReplayError, TrialReplay, replayable

    records = list(RecordLog(log_path).records.values())
    kept = replayable(records)
    if len(kept) < len(records):
        print(
            f"view: {len(records) - len(kept)} of {len(records)} records in {log_path} predate "
            "replays and are left out (run them again into a new --out to replay them)"
        )
    if not kept:
        print(f"error: no record in {log_path} can be replayed", file=sys.stderr)
        return 2
    try:
        server = start_server(host, port)
    except ViewerError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    try:
        TrialReplay(server, kept)
    except ReplayError as error:
        server.stop()
        print(f"error: {error}", file=sys.stderr)
        return 2
    serve_forever(server)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
