"""Grasp proposals for your own depth image, from a stored experience database.

    python -m dgcmjax.commands.propose [--model M] --db DIR --depth depth.png \\
        --mask mask.png --intrinsics fx,fy,cx,cy --json grasps.json [--png grasps.png]

Inputs: depth as ``.npy`` (float metres, or integer millimetres) or a 16-bit ``.png``
(millimetres, 0 = no return); mask as ``.npy`` or ``.png`` (non-zero = object), the depth's
resolution; intrinsics of the depth image in pixels. Output JSON: the clustered grasps, best first
(``T_cam_grasp`` 4x4 in the camera frame, OpenCV axes, metres; gripper z = approach, x = closing),
every transferred proposal with the experience it came from, the experiences that gave none and
why, the nearest experiences, and the time per stage. A grasp that repeats a failed attempt stored
in the database (``remember --outcome failed``) is listed after the others, marked
``"repeats_failure": true``. Build a database with
``python -m dgcmjax.commands.experience_db`` (``list``, ``export``, ``import``) or the Python API.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from dgcmjax.experience.image_io import InputFileError, parse_intrinsics, read_image
from dgcmjax.network.bundled import BUNDLED_MODEL
from render.preprocess import PreprocessError


def _roi_points(points: np.ndarray, roi: np.ndarray | None) -> list[list[float]]:
    """Camera-frame points (metres, to 0.1 mm) of the crop's ROI pixels; [] without a ROI."""
    if roi is None:
        return []
    return np.round(points[roi], 4).tolist()


def failed_repeats(
    result, memory, depth: np.ndarray, mask: np.ndarray, K: np.ndarray
) -> list[bool]:
    """For each of ``result``'s clustered grasps, whether it repeats a failed attempt stored in
    the database (:class:`dgcmjax.experience.failures.FailureMemory`, carried onto this view)."""
    failures = memory.carried(depth, mask, K) if result.clusters else []
    return memory.rejected([c.T_cam_grasp for c in result.clusters], failures)


def result_json(result) -> dict:
    """The JSON-ready summary of a :class:`dgcmjax.experience.proposer.ProposalResult`."""
    by_id = {e.id: e for e in result.experiences}
    proposals = result.proposals
    return {
        "grasps": [
            {
                "T_cam_grasp": c.T_cam_grasp.tolist(),
                "width": c.width,
                "score": c.score,
                "experiences": [proposals[k].experience_id for k in c.members],
            }
            for c in result.clusters
        ],
        "proposals": [
            {
                "T_cam_grasp": p.T_cam_grasp.tolist(),
                "width": p.width,
                "score": p.score,
                "descriptor_distance": p.distance,
                "experience_id": p.experience_id,
                "roi_pixels": int(p.roi_input.sum()) if p.roi_input is not None else 0,
                "icp_fitness": p.icp_fitness,
                "agreement": p.agreement,
                "roi_input_points": _roi_points(result.crop.points, p.roi_input),
            }
            for p in proposals
        ],
        "failures": [
            {"experience_id": f.experience_id, "reason": f.reason} for f in result.failures
        ],
        "nearest": [
            {
                "id": int(i),
                "distance": float(d),
                "class_name": by_id[int(i)].class_name,
                "object_id": by_id[int(i)].object_id,
                "rotation_deg": by_id[int(i)].rotation_deg,
                "source": by_id[int(i)].source,
            }
            for i, d in zip(result.neighbour_ids, result.neighbour_distances, strict=True)
        ],
        "timings_ms": result.timings_ms,
    }


def _picture(result) -> bytes:
    """The PNG bytes of :func:`dgcmjax.experience.drawing.proposal_sheet` of ``result``."""
    import io

    from dgcmjax.experience.drawing import proposal_sheet

    buf = io.BytesIO()
    proposal_sheet(result).save(buf, format="PNG")
    return buf.getvalue()


def _write_failure(path: Path, error: OSError) -> str:
    """The message for an output file that could not be written."""
    import errno

    if error.errno == errno.ENOSPC:
        fix = f"the disk holding {path.parent} is full: free space there or write elsewhere"
    else:
        fix = f"check that {path.parent} exists or can be made, and is writable"
    return f"cannot write {path} ({error}): {fix}; an older {path.name}, if any, is unchanged"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m dgcmjax.commands.propose",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--model", default=str(BUNDLED_MODEL), help="model file (default: the bundled one)"
    )
    parser.add_argument("--db", required=True, help="experience database directory")
    parser.add_argument("--depth", required=True)
    parser.add_argument("--mask", required=True)
    parser.add_argument("--intrinsics", required=True, help="fx,fy,cx,cy in pixels")
    parser.add_argument("--json", required=True, help="where to write the grasps")
    parser.add_argument("--png", default=None, help="a picture of the proposal")
    parser.add_argument("--backend", default="numpy", choices=("numpy", "jax"))
    parser.add_argument("-k", type=int, default=10, help="experiences retrieved (>= 1)")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if args.k < 1:
        print(f"error: -k must be at least 1 (experiences), got {args.k}", file=sys.stderr)
        return 2

    from dgcmjax.experience.database import ExperienceDB, ExperienceDBError
    from dgcmjax.experience.failures import FailureMemory, tried_last
    from dgcmjax.experience.proposer import GraspProposer
    from dgcmjax.network.loading import load_model, model_fingerprint
    from dgcmjax.network.numpy_model import ModelFileError
    from render.tempfiles import replace_atomic

    try:
        depth = read_image(args.depth, "depth")
        mask = read_image(args.mask, "mask")
        K = parse_intrinsics(args.intrinsics)
        model = load_model(args.model, args.backend)
        with ExperienceDB.open(
            args.db, model_fingerprint=model_fingerprint(args.model), readonly=True
        ) as db:
            result = GraspProposer(model, db, k=args.k).propose(depth, mask, K)
            repeats = failed_repeats(result, FailureMemory(model, db), depth, mask, K)
    except (InputFileError, PreprocessError, ModelFileError, ExperienceDBError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    result = dataclasses.replace(result, clusters=tried_last(result.clusters, repeats))
    summary = {"model": str(args.model), "db": str(args.db), **result_json(result)}
    for grasp, repeat in zip(summary["grasps"], tried_last(repeats, repeats), strict=True):
        grasp["repeats_failure"] = repeat
    summary["query"] = {  # what python -m dgcmjax.commands.view needs to show the input in 3D
        "depth": str(Path(args.depth).resolve()),
        "mask": str(Path(args.mask).resolve()),
        "intrinsics": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])],
    }
    summary["paths"] = {
        "db": str(Path(args.db).resolve()),
        "model": str(Path(args.model).resolve()),
    }
    outputs = [(Path(args.json), lambda: json.dumps(summary, indent=1).encode())]
    if args.png:
        outputs.append((Path(args.png), lambda: _picture(result)))
    for path, render in outputs:
        try:
            replace_atomic(path, render())  # all or nothing: no partial file, no *.tmp-*
        except OSError as error:
            print(f"error: {_write_failure(path, error)}", file=sys.stderr)
            return 2
    best = result.best
    if best is None:
        print(f"no grasp: {len(result.failures)} experiences failed to transfer", file=sys.stderr)
        return 1
    print(
        f"best grasp: score {best.score:.3f} from {len(best.members)} proposals, "
        f"width {best.width * 100:.1f} cm, at {np.round(best.T_cam_grasp[:3, 3], 3).tolist()} m"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
