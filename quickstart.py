"""The quickstart's main job: a small dataset, its throughput, a picture, a short training run.

    python quickstart.py [--out runs/quickstart] [--tiny]

Generates configs/data/smoke.py's dataset (320 views of 8 procedural objects), benchmarks data
generation on it, writes a contact sheet, and trains configs/train/smoke.py for a minute (it
generates its own 64 px data); then, with the bundled model (dgcmjax/models/small.npz), stores one
rendered view of each of four unseen objects as an experience and proposes grasps for new views
of them (``proposal-<class>.png`` and ``.json``); last, a few grasp trials of the simulated robot
with DGCM-Net (``trials/``, ``trial.gif``). ``--tiny`` runs every step at its smallest (the
end-to-end test's run): 30 views of 3 objects, one benchmark shard and round on one worker, 4
training steps on 60 views, two proposals and one trial.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

from configs.loader import load_config
from dgcmjax.network.bundled import BUNDLED_MODEL
from render import bench
from render.generate import generate
from render.preview import preview

REPO = Path(__file__).resolve().parent
PROPOSAL_CLASSES = ("can", "mug", "cup", "bottle")  # the unseen objects of the proposals
# --tiny: the data config's overrides (3 objects x 2 poses x 5 scales), the training config's
# (4 steps on 64 px views of 2 instances of each: the second held out), the proposals' classes.
TINY_DATA = (
    "--config.objects=can,mug,box",
    "--config.instances_per_class=1",
    "--config.poses_per_object=2",
    "--config.samples_per_shard=10",
)
TINY_TRAIN_DATA = (
    "--config.crop_size=64",
    "--config.objects=can,mug,box",
    "--config.instances_per_class=2",
    "--config.poses_per_object=2",
)
TINY_TRAIN = (
    "--config.steps=4",
    "--config.lr_decay_steps=2",
    "--config.log_every=2",
    "--config.eval_every=4",
    "--config.checkpoint_every=4",
    f"--config.data.overrides={TINY_TRAIN_DATA!r}",
)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", default=str(REPO / "runs" / "quickstart"))
    parser.add_argument("--tiny", action="store_true", help="every step at its smallest (tests)")
    args = parser.parse_args(argv)
    out = Path(args.out)
    data_flags = TINY_DATA if args.tiny else ()
    workers = 1 if args.tiny else None
    config = load_config(REPO / "configs" / "data" / "smoke.py", data_flags)
    summary = generate(config, out / "data", workers=workers)
    print(
        f"dataset: {summary['samples']} new samples in {out / 'data'} "
        f"({summary['samples_per_s']:.0f} samples/s with {summary['workers']} workers)"
    )
    report = bench.run(
        load_config(REPO / "configs" / "data" / "smoke.py", data_flags),
        shards=1 if args.tiny else 5,
        workers=workers,
        rounds=1 if args.tiny else 3,
    )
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
    from dgcmjax.training.loop import train

    train_flags = TINY_TRAIN if args.tiny else ()
    metrics = train(
        load_config(REPO / "configs" / "train" / "smoke.py", train_flags), out / "train"
    )
    print("smoke training, last step:")
    for key, value in sorted(metrics.items()):
        print(f"  {key:34s} {value:10.4f}")
    print(f"tensorboard --logdir {out / 'train' / 'tb'}")
    propose_from_experience(out, PROPOSAL_CLASSES[:2] if args.tiny else PROPOSAL_CLASSES)
    simulated_trials(out, ("--config.poses_per_object=1",) if args.tiny else (), args.tiny)
    return 0


def simulated_trials(out: Path, overrides: Sequence[str] = (), one_class: bool = False) -> None:
    """Grasp trials on the simulated robot with DGCM-Net (configs/trials/smoke.py: a can and a
    mug, two poses each, with ``overrides``; the can alone with ``one_class``; ``python
    evaluate.py trials`` runs the paper's protocol)."""
    from robot.experiments.records import format_table
    from robot.experiments.trials import run_trials

    config = load_config(REPO / "configs" / "trials" / "smoke.py", overrides)
    summary = run_trials(
        config,
        "dgcm",
        out / "trials",
        str(BUNDLED_MODEL),
        objects="can" if one_class else None,
        video=out / "trial.gif",
    )
    print(format_table(summary, "dgcm"))
    print(f"trial video: {summary.get('video')}; records: {summary['records']}")


def propose_from_experience(out: Path, classes: Sequence[str] = PROPOSAL_CLASSES) -> None:
    """Grasps from experience with the bundled model: a database of one view of instance 5 of
    each of ``classes``, then a proposal for a new view of each (the accuracy at scale:
    ``python -m dgcmjax.commands.transfer_accuracy``)."""
    import shutil

    from dgcmjax.commands.propose import result_json
    from dgcmjax.experience.clustering import grasp_error
    from dgcmjax.experience.database import ExperienceDB
    from dgcmjax.experience.drawing import proposal_sheet
    from dgcmjax.experience.offline import render_views
    from dgcmjax.experience.proposer import GraspProposer
    from dgcmjax.network.loading import load_model, model_fingerprint
    from render.camera import HSR_HEAD
    from render.objects import make_procedural

    model_path = BUNDLED_MODEL
    model = load_model(model_path)
    objects = [make_procedural(name, 5, seed=0) for name in classes]
    views = render_views(objects, views=2, seed=0)
    shutil.rmtree(out / "experiences", ignore_errors=True)
    size = model.config.crop_size
    with ExperienceDB.create(
        out / "experiences", model_fingerprint(model_path), model.config.descriptor_dim, size
    ) as db:
        for stored, _ in views:
            db.add_group(stored.experience_group(model))
        print(f"experience database: {len(db)} rows in {out / 'experiences'}")
        proposer = GraspProposer(model, db)
        for _, query in views:
            result = proposer.propose(query.depth, query.mask, HSR_HEAD.K)
            dt, dr = grasp_error(result.best.T_cam_grasp, query.T_cam_grasp)
            ms = sum(result.timings_ms.values())
            print(
                f"  new view of {query.object_id}: nearest {result.experiences[0].object_id}, "
                f"grasp off the annotation by {dt * 100:.1f} cm / {dr:.1f} deg ({ms:.0f} ms)"
            )
            name = f"proposal-{query.class_name}"
            proposal_sheet(result).save(out / f"{name}.png")
            (out / f"{name}.json").write_text(json.dumps(result_json(result), indent=1))
    print(f"proposal pictures: {out}/proposal-*.png")


if __name__ == "__main__":
    raise SystemExit(main())
