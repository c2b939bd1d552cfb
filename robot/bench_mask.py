"""Benchmark of ``keep_bottom`` (robot/footprint.py): the object's bottom pixels it brings back
into the mask, against the simulator's ground truth, on the single-object trial scenes.

    python -m robot.bench_mask --json mask-bottom.json [--config configs/trials/paper.py]
        [--objects can,mug] [--poses 5]

Each target of the config (``objects`` at ``target_instances``), each pose: the scene is reset
with the trial's seed, as a trial is, and its head-camera depth, ideal and through the sensor
model (the trial's noise stream, ``robot.trial.observe``), segmented as a trial segments
(``segment_object``), with and without ``keep_bottom``. Ground truth: the simulator's instance
mask of the object (``Scene.instance_masks``); its **bottom pixels** are those whose ideal point
lies less than 6 mm above the table top (world z). Per depth kind, summed over scenes and per
class: the bottom pixels (through the sensor, those with a return), the fraction of them in the
plain and in the kept-bottom mask, the pixels ``keep_bottom`` adds outside the object (false
positives; also those more than 2 px from it, beyond the sensor's 0.5 px lateral jitter of the
ground truth), and both masks' IoU with the object's pixels.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
from scipy.ndimage import binary_dilation

from configs.loader import load_config
from render.camera import pixel_rays
from render.checkout import commit
from robot.experiments.records import protocol_objects
from robot.experiments.trials import seed_indices, trial_seed
from robot.scene import Scene
from robot.segmentation import SegmentationError, segment_object
from robot.trial import observe

REPO = Path(__file__).resolve().parents[1]
BOTTOM_M = 0.006  # ground-truth bottom: ideal points less than this above the table top
FAR_PX = 2  # a false positive "far" lies more than this many pixels from the object
COUNTS = ("bottom", "plain_bottom", "kept_bottom", "added", "false", "false_far", "failed")
COUNTS += ("object", "plain_inter", "plain_union", "kept_inter", "kept_union")


def bottom_truth(scene: Scene, ideal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) bool the object's pixels (simulator's instance mask, with an ideal return) and
    (H, W) bool its bottom pixels (ideal point below ``BOTTOM_M`` above the table top)."""
    obj = (scene.instance_masks() == 0) & (ideal > 0)
    points = pixel_rays(scene.K, *ideal.shape) * ideal[..., None].astype(np.float64)
    T = scene.T_world_camera()
    height = points @ T[2, :3] + T[2, 3] - scene.table_top_z
    return obj, obj & (height < BOTTOM_M)


def scene_counts(depth: np.ndarray, obj: np.ndarray, bottom: np.ndarray, K, seed: int) -> dict:
    """The :data:`COUNTS` of one depth image (pixels): ``bottom`` only where ``depth`` returns."""
    counts = dict.fromkeys(COUNTS, 0)
    try:
        plain = segment_object(depth, K, rng_seed=seed).mask
        kept = segment_object(depth, K, rng_seed=seed, keep_bottom=True).mask
    except SegmentationError:
        counts["failed"] = 1
        return counts
    bottom = bottom & (depth > 0)
    added = kept & ~plain
    near = binary_dilation(obj, np.ones((2 * FAR_PX + 1,) * 2, dtype=bool))
    counts.update(
        bottom=int(bottom.sum()),
        plain_bottom=int((plain & bottom).sum()),
        kept_bottom=int((kept & bottom).sum()),
        added=int(added.sum()),
        false=int((added & ~obj).sum()),
        false_far=int((added & ~near).sum()),
        object=int(obj.sum()),
        plain_inter=int((plain & obj).sum()),
        plain_union=int((plain | obj).sum()),
        kept_inter=int((kept & obj).sum()),
        kept_union=int((kept | obj).sum()),
    )
    return counts


def figures(counts: dict) -> dict:
    """The summed ``counts`` and the fractions they give."""
    bottom = max(counts["bottom"], 1)
    return {
        **counts,
        "plain_bottom_fraction": round(counts["plain_bottom"] / bottom, 4),
        "kept_bottom_fraction": round(counts["kept_bottom"] / bottom, 4),
        "false_fraction_of_added": round(counts["false"] / max(counts["added"], 1), 4),
        "plain_iou": round(counts["plain_inter"] / max(counts["plain_union"], 1), 4),
        "kept_iou": round(counts["kept_inter"] / max(counts["kept_union"], 1), 4),
    }


def benchmark(config, objects: str, poses: int) -> dict:
    """Both depth kinds' :func:`figures`, summed and per class, over ``objects`` x ``poses``."""
    targets = protocol_objects(objects, config.target_instances, config.library_seed)
    sums = {kind: defaultdict(lambda: dict.fromkeys(COUNTS, 0)) for kind in ("ideal", "sensor")}
    scenes = 0
    for index, obj in zip(seed_indices(config, targets, objects), targets, strict=True):
        with Scene(obj) as scene:
            for pose in range(poses):
                seed = trial_seed(config, index, pose)
                scene.reset(seed)
                ideal = observe(scene, None)
                truth, bottom = bottom_truth(scene, ideal)
                for kind, depth in (("ideal", ideal), ("sensor", observe(scene, seed))):
                    counts = scene_counts(depth, truth, bottom, scene.K, seed)
                    for key in ("all", obj.class_name):
                        for name, n in counts.items():
                            sums[kind][key][name] += n
                scenes += 1
    report: dict = {"scenes": scenes}
    for kind, by_class in sums.items():
        report[kind] = figures(by_class.pop("all"))
        report[kind]["per_class"] = {c: figures(v) for c, v in sorted(by_class.items())}
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m robot.bench_mask", description=__doc__)
    parser.add_argument("--config", default=str(REPO / "configs" / "trials" / "paper.py"))
    parser.add_argument("--objects", default=None, help="class names (default: the config's)")
    parser.add_argument("--poses", type=int, default=None, help="default: poses_per_object")
    parser.add_argument("--json", default=None, help="where to write the figures")
    args = parser.parse_args(argv)
    config = load_config(args.config)
    started = time.perf_counter()
    report = {
        "commit": commit(),
        "config": args.config,
        **benchmark(config, args.objects or config.objects, args.poses or config.poses_per_object),
        "seconds": None,
    }
    report["seconds"] = round(time.perf_counter() - started, 1)
    for kind in ("ideal", "sensor"):
        f = report[kind]
        print(
            f"{kind}: bottom pixels {f['bottom']}, in plain mask {f['plain_bottom_fraction']:.3f},"
            f" in kept-bottom mask {f['kept_bottom_fraction']:.3f}; added {f['added']}, outside"
            f" the object {f['false']} ({f['false_far']} beyond {FAR_PX} px); IoU"
            f" {f['plain_iou']:.3f} -> {f['kept_iou']:.3f}; failed {f['failed']}"
        )
        for name, c in f["per_class"].items():
            print(
                f"  {name:8s} bottom {c['bottom']:6d} plain {c['plain_bottom_fraction']:.3f} "
                f"kept {c['kept_bottom_fraction']:.3f} added {c['added']:6d} false {c['false']:5d}"
                f" far {c['false_far']:5d}"
            )
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
