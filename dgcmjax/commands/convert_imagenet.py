"""Convert torchvision's ResNet-50 weights into the ``.npz`` ImageNet initialisation reads.

    python -m dgcmjax.commands.convert_imagenet --torch resnet50-0676ba61.pth --out resnet50_imagenet.npz

Needs PyTorch; the format is described in :mod:`dgcmjax.network.imagenet`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from dgcmjax.network.imagenet import convert_torch


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m dgcmjax.commands.convert_imagenet",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--torch", required=True, help="torchvision resnet50 .pth state dict")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    print(f"wrote {convert_torch(Path(args.torch), Path(args.out))}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
