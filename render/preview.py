"""A contact sheet of a dataset, to look at.

    python -m render.preview DIR --out sheet.png [--samples 6] [--pairs 3] [--seed 0]

Top: a few samples, one row each: depth, normals, VD-NOC, mask (with class and object id).
Bottom: positive pairs (normals of both views, the target V_{i;e}, overlap) and negative pairs.
Colours: normals and VD-NOC map [-1, 1] to [0, 255] per channel (x red, y green, z blue); depth is
grey, near bright; background black.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from render.dataset import Dataset, open_dataset
from render.pairs import is_positive_pair, pair_target, visible_overlap

TILE = 128
LABEL_H = 14


def colour_signed(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(S, S, 3) values in [-1, 1] -> uint8 RGB, black off the mask."""
    rgb = np.clip((image + 1.0) * 127.5, 0, 255).astype(np.uint8)
    return np.where(mask[..., None], rgb, 0).astype(np.uint8)


def colour_depth(depth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(S, S) metres -> uint8 grey RGB, nearest bright, stretched over the object's range."""
    grey = np.zeros(depth.shape, dtype=np.uint8)
    if mask.any():
        lo, hi = depth[mask].min(), depth[mask].max()
        grey[mask] = (255 - 200 * (depth[mask] - lo) / max(hi - lo, 1e-6)).astype(np.uint8)
    return np.repeat(grey[..., None], 3, axis=-1)


def tile(image: np.ndarray, label: str) -> Image.Image:
    img = Image.fromarray(image).resize((TILE, TILE), Image.NEAREST)
    out = Image.new("RGB", (TILE, TILE + LABEL_H), (40, 40, 40))
    out.paste(img, (0, LABEL_H))
    ImageDraw.Draw(out).text((2, 1), label[:24], fill=(230, 230, 230))
    return out


def sample_row(s: Mapping) -> list[Image.Image]:
    m = s["mask"]
    name = f"{s['object_id']} #{s['sample_index']}"
    return [
        tile(colour_depth(s["depth"], m), name),
        tile(colour_signed(s["normals"], m), "normals"),
        tile(colour_signed(s["vdnoc"], m), "VD-NOC"),
        tile(np.repeat((m * 255).astype(np.uint8)[..., None], 3, axis=-1), "mask"),
    ]


def pair_row(a: Mapping, b: Mapping) -> list[Image.Image]:
    overlap = (
        visible_overlap(a["visible"], b["visible"])
        if a["object_index"] == b["object_index"]
        else 0.0
    )
    positive = is_positive_pair(a, b)
    kind = "positive" if positive else "negative"
    row = [
        tile(colour_signed(a["normals"], a["mask"]), f"{kind} {a['object_id']}"),
        tile(colour_signed(b["normals"], b["mask"]), f"{b['object_id']} ov {overlap:.2f}"),
    ]
    if positive:
        row.append(tile(colour_signed(pair_target(a, b), a["mask"]), "target V_i;e"))
        row.append(tile(colour_signed(b["vdnoc"], b["mask"]), "VD-NOC of e"))
    return row


def find_pairs(
    ds: Dataset, rng: np.random.Generator, count: int, positive: bool, tries: int = 400
) -> list[tuple[dict, dict]]:
    """Up to ``count`` pairs of the wanted kind found by random search."""
    found: list[tuple[dict, dict]] = []
    for _ in range(tries):
        if len(found) >= count:
            break
        i = int(rng.integers(len(ds)))
        a = ds[i]
        if positive:  # a nearby view of the same object: same pose or a neighbouring one
            j = int(np.clip(i + rng.integers(-6, 7), 0, len(ds) - 1))
        else:
            j = int(rng.integers(len(ds)))
        if j == i:
            continue
        b = ds[j]
        if is_positive_pair(a, b) == positive:
            found.append((a, b))
    return found


def contact_sheet(rows: Sequence[Sequence[Image.Image]]) -> Image.Image:
    width = max(len(r) for r in rows) * TILE
    height = len(rows) * (TILE + LABEL_H)
    sheet = Image.new("RGB", (width, height), (20, 20, 20))
    for r, row in enumerate(rows):
        for c, img in enumerate(row):
            sheet.paste(img, (c * TILE, r * (TILE + LABEL_H)))
    return sheet


def preview(
    root: str | Path, out: str | Path, samples: int = 6, pairs: int = 3, seed: int = 0
) -> Path:
    ds = open_dataset(root)
    rng = np.random.default_rng(seed)
    picks = rng.choice(len(ds), size=min(samples, len(ds)), replace=False)
    rows = [sample_row(ds[int(i)]) for i in sorted(picks)]
    rows += [pair_row(a, b) for a, b in find_pairs(ds, rng, pairs, positive=True)]
    rows += [pair_row(a, b) for a, b in find_pairs(ds, rng, pairs, positive=False)]
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    contact_sheet(rows).save(out)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m render.preview",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("root", help="dataset directory")
    parser.add_argument("--out", required=True, help="PNG file to write")
    parser.add_argument("--samples", type=int, default=6)
    parser.add_argument("--pairs", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    path = preview(args.root, args.out, args.samples, args.pairs, args.seed)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
