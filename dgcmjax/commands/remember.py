"""Store a grasp on your own depth image as an experience (creates the database if absent).

    python -m dgcmjax.commands.remember [--model M] --db DIR --depth depth.png \\
        --mask mask.png --intrinsics fx,fy,cx,cy --grasp grasp.json [--class-name mug] [--mirror]
        [--outcome failed]

``grasp.json``: ``{"T_cam_grasp": 4x4 (camera frame, OpenCV axes, metres; gripper z = approach,
x = closing), "width": metres}``. The view is preprocessed as every input is, encoded, and stored
with its four in-plane-rotated duplicates in one transaction (``python -m
dgcmjax.commands.experience_db list DIR`` shows it). ``--mirror`` stores the view mirrored left to
right as a second group (source ``<source>:mirrored``): for an object with a plane of mirror
symmetry, such as a mug through its handle, it is the same grasp seen at another pose.
``--outcome failed`` stores a grasp that did not hold, as a negative experience: never transferred,
it turns away proposals that repeat it (:mod:`dgcmjax.experience.failures`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from dgcmjax.experience.image_io import InputFileError, parse_intrinsics, read_image
from dgcmjax.network.bundled import BUNDLED_MODEL
from render.preprocess import PreprocessError


def read_grasp(path: str | Path) -> tuple[np.ndarray, float]:
    """(T_cam_grasp (4, 4), width) of a grasp JSON file."""
    path = Path(path)
    try:
        spec = json.loads(path.read_text())
        T = np.asarray(spec["T_cam_grasp"], dtype=np.float64)
        width = float(spec["width"])
    except FileNotFoundError:
        raise InputFileError(f"grasp file {path} does not exist") from None
    except (ValueError, KeyError, TypeError) as error:
        raise InputFileError(
            f'grasp file {path} needs {{"T_cam_grasp": 4x4, "width": metres}}: {error}'
        ) from None
    if T.shape != (4, 4):
        raise InputFileError(f"grasp file {path}: T_cam_grasp must be 4x4, got {T.shape}")
    return T, width


def check_transferable(rows, grasp_path: str | Path) -> None:
    """InputFileError unless the view as seen has enough object pixels between the fingers of
    its grasp for a transfer (:data:`dgcmjax.experience.transfer.MIN_ROI_POINTS`): otherwise the
    stored grasp could never be carried onto a new view."""
    from dgcmjax.experience.transfer import MIN_ROI_POINTS

    pixels = int(rows[0].roi.sum())
    if pixels < MIN_ROI_POINTS:
        raise InputFileError(
            f"the grasp of {grasp_path} has {pixels} object pixels between its fingers in this "
            f"view (a transfer needs {MIN_ROI_POINTS}), so it could never be proposed: give "
            "T_cam_grasp in this depth image's camera frame (OpenCV axes, metres), on the "
            "masked object; nothing was stored"
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m dgcmjax.commands.remember",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--model", default=str(BUNDLED_MODEL), help="model file (default: the bundled one)"
    )
    parser.add_argument("--db", required=True)
    parser.add_argument("--depth", required=True)
    parser.add_argument("--mask", required=True)
    parser.add_argument("--intrinsics", required=True, help="fx,fy,cx,cy in pixels")
    parser.add_argument("--grasp", required=True, help="JSON with T_cam_grasp and width")
    parser.add_argument("--class-name", default=None)
    parser.add_argument("--object-id", default=None)
    parser.add_argument("--source", default="annotation")
    parser.add_argument(
        "--mirror",
        action="store_true",
        help="also store the view mirrored (objects with a plane of mirror symmetry)",
    )
    parser.add_argument(
        "--outcome",
        choices=("succeeded", "failed"),
        default="succeeded",
        help="whether the grasp held (default) or failed (stored as a negative experience)",
    )
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)

    from dgcmjax.experience.database import ExperienceDB, ExperienceDBError, validate_group
    from dgcmjax.experience.record import group_from_image
    from dgcmjax.network.loading import load_model, model_fingerprint
    from dgcmjax.network.numpy_model import ModelFileError
    from render.preprocess import as_metres

    try:
        depth = as_metres(read_image(args.depth, "depth"))
        mask = read_image(args.mask, "mask").astype(bool)
        K = parse_intrinsics(args.intrinsics)
        T, width = read_grasp(args.grasp)
        model = load_model(args.model)
        labels = {"object_id": args.object_id, "class_name": args.class_name}
        groups = [group_from_image(model, depth, mask, K, T, width, source=args.source, **labels)]
        if args.mirror:
            source = f"{args.source}:mirrored"
            groups.append(
                group_from_image(
                    model, depth, mask, K, T, width, source=source, mirror=True, **labels
                )
            )
        cfg = model.config
        for rows in groups:
            for row in rows:
                row.outcome = args.outcome
            check_transferable(rows, args.grasp)
            validate_group(rows, cfg.crop_size, cfg.descriptor_dim)  # before a database is made
        fingerprint = model_fingerprint(args.model)
        with ExperienceDB.open_or_create(
            args.db, fingerprint, cfg.descriptor_dim, cfg.crop_size
        ) as db:
            ids = [db.add_group(rows) for rows in groups]
            total = len(db)
    except (InputFileError, PreprocessError, ModelFileError, ExperienceDBError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    for name, group in zip(("group", "its mirrored group"), ids, strict=False):
        print(
            f"stored {name} {group[0]} ({len(group)} rows with the rotated duplicates, "
            f"{args.outcome})"
        )
    print(f"{total} rows in {args.db}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
