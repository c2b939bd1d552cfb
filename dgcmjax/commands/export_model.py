"""Export a trained run's weights and network config into one ``.npz`` (no JAX needed to read).

    python -m dgcmjax.commands.export_model --workdir runs/small --out model.npz [--step N] [--kernels float16]

The file's layout: :mod:`dgcmjax.network.model_file`. ``--kernels float16`` halves the file
(biases and batch norm stay float32; readers cast to float32).
"""

from __future__ import annotations

import argparse
import sys

from dgcmjax.network.model_file import KERNEL_DTYPES
from dgcmjax.training.export import export


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m dgcmjax.commands.export_model",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--workdir", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--step", type=int, default=None)
    parser.add_argument(
        "--kernels",
        choices=KERNEL_DTYPES,
        default="float32",
        help="dtype of the stored kernels (float16: half the file; the bundled model's)",
    )
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    path = export(args.workdir, args.out, args.step, args.kernels)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
