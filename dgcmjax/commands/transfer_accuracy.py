"""Offline grasp-transfer accuracy on rendered views (:mod:`dgcmjax.experience.offline`).

python -m dgcmjax.commands.transfer_accuracy [--model M] --json offline.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from dgcmjax.experience.offline import (
    CLASSES,
    INSTANCES,
    LIBRARY_SEED,
    evaluate,
    render_views,
)
from dgcmjax.experience.transfer import DEFAULT_SETTINGS, TransferSettings
from dgcmjax.network.bundled import BUNDLED_MODEL
from render.objects import make_procedural


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m dgcmjax.commands.transfer_accuracy",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--model", default=str(BUNDLED_MODEL), help="model file (default: the bundled one)"
    )
    parser.add_argument("--backend", default="numpy", choices=("numpy", "jax"))
    parser.add_argument("--classes", default=",".join(CLASSES))
    parser.add_argument("--instances", default=",".join(map(str, INSTANCES)))
    parser.add_argument("--views", type=int, default=12, help="views rendered per instance")
    parser.add_argument("--experiences", default="1,2", help="experiences per instance to test")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument(
        "--paper-transfer",
        action="store_true",
        help="the paper's transfer: rotation from the ROI's correspondences, full ICP",
    )
    parser.add_argument("--json", default=None)
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)

    from dgcmjax.network.loading import load_model

    model = load_model(args.model, args.backend)
    objects = [
        make_procedural(name, int(i), seed=LIBRARY_SEED)
        for name in args.classes.split(",")
        for i in args.instances.split(",")
    ]
    settings = DEFAULT_SETTINGS
    if args.paper_transfer:
        settings = TransferSettings(
            rotation_region="roi",
            trim=0.0,
            object_icp=False,
            icp_mode="full",
            agreement_distance=None,
        )
    t0 = time.perf_counter()
    per_object = render_views(objects, args.views, args.seed)
    report: dict = {
        "model": str(args.model),
        "views_per_instance": args.views,
        "transfer": dataclasses.asdict(settings),
        "results": {},
    }
    for setting in ("all", "other-instances"):
        report["results"][setting] = {}
        for n in (int(x) for x in args.experiences.split(",")):
            accuracy, records = evaluate(model, per_object, n, setting, settings)
            report["results"][setting][str(n)] = {
                "accuracy": accuracy,
                "queries": len(records),
                "median_ms_per_query": float(np.median([r["ms"] for r in records])),
                "records": records,
            }
            table = "  ".join(f"{k} {v:.3f}" for k, v in accuracy.items())
            print(f"{setting}, {n} experience(s) per instance: {table}  ({len(records)} queries)")
    report["seconds"] = time.perf_counter() - t0
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
