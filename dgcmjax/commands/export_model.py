"""Export a trained run's weights and network config into one ``.npz`` (no JAX needed to read).

    python -m dgcmjax.commands.export_model --workdir runs/small --out model.npz [--step N] [--kernels float16]
    python -m dgcmjax.commands.export_model --workdir W --out model.npz --max-part-mb 16   (also in parts)
    python -m dgcmjax.commands.export_model --join model.part-*-of-N.npz --out model.npz

The file's layout: :mod:`dgcmjax.network.model_file`. ``--kernels float16`` halves the file
(biases and batch norm stay float32; readers cast to float32).
"""

from __future__ import annotations

import argparse
import sys

from dgcmjax.network import model_parts
from dgcmjax.network.model_file import KERNEL_DTYPES
from dgcmjax.training.export import export


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m dgcmjax.commands.export_model",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--workdir", default=None, help="the training run to export")
    parser.add_argument("--out", required=True)
    parser.add_argument(
        "--join",
        nargs="+",
        default=None,
        metavar="PART",
        help="instead of --workdir: join the parts of a split model file into --out",
    )
    parser.add_argument(
        "--max-part-mb",
        type=float,
        default=None,
        help="also cut --out into parts of at most this many MiB (<stem>.part-K-of-N.npz)",
    )
    parser.add_argument("--step", type=int, default=None)
    parser.add_argument(
        "--kernels",
        choices=KERNEL_DTYPES,
        default="float32",
        help="dtype of the stored kernels (float16: half the file; the bundled model's)",
    )
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if (args.workdir is None) == (args.join is None):
        parser.error("give either --workdir (export a run) or --join PART... (join parts)")
    try:
        if args.join:
            path = model_parts.join(args.join, args.out)
        else:
            path = export(args.workdir, args.out, args.step, args.kernels)
        print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
        if args.max_part_mb:
            for part in model_parts.split(path, int(args.max_part_mb * 2**20)):
                print(f"wrote {part} ({part.stat().st_size / 1e6:.1f} MB)")
    except (model_parts.PartsError, OSError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
