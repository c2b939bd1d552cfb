"""The quickstart's main job: a small dataset, its throughput, a picture, a short training run.

    python quickstart.py [--out runs/quickstart]

Generates configs/data/smoke.py's dataset (320 views of 8 procedural objects), benchmarks data
generation on it, writes a contact sheet, and trains configs/train/smoke.py for a minute (it
generates its own 64 px data). Later stages (grasp transfer, trials) join here as they land.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from dgcmjax.config import load_config
from render import bench
from render.generate import generate
from render.preview import preview

REPO = Path(__file__).resolve().parent


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", default=str(REPO / "runs" / "quickstart"))
    args = parser.parse_args()
    out = Path(args.out)
    config = load_config(REPO / "configs" / "data" / "smoke.py")
    summary = generate(config, out / "data")
    print(
        f"dataset: {summary['samples']} new samples in {out / 'data'} "
        f"({summary['samples_per_s']:.0f} samples/s with {summary['workers']} workers)"
    )
    report = bench.run(load_config(REPO / "configs" / "data" / "smoke.py"), shards=5, workers=None)
    (out / "bench.json").write_text(json.dumps(report, indent=2) + "\n")
    keys = (
        "samples_per_s",
        "samples_per_s_1worker",
        "render_only_per_s",
        "pipeline_vs_render",
        "workers_speedup",
        "bytes_per_sample",
    )
    print("data-generation benchmark on the smoke config (seconds of work, so start-up weighs;")
    print("`python -m render.bench --config configs/data/paper.py` measures at scale):")
    for key in keys:
        print(f"  {key:24s} {report[key]:10.2f}")
    sheet = preview(out / "data", out / "preview.png")
    print(f"preview: {sheet}")
    # Training: the smoke config (a tiny network, about a minute).
    from dgcmjax.trainer import train

    metrics = train(load_config(REPO / "configs" / "train" / "smoke.py"), out / "train")
    print("smoke training, last step:")
    for key, value in sorted(metrics.items()):
        print(f"  {key:34s} {value:10.4f}")
    print(f"tensorboard --logdir {out / 'train' / 'tb'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
