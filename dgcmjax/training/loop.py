"""The training loop behind ``train.py``: data, split, steps, checkpoints, logs, evaluation.

A workdir holds ``config.json``, ``checkpoints/`` (orbax, the last ``keep_checkpoints``),
``metrics.jsonl`` (one line per logged step) and ``tb/`` (tensorboardX events). Running again on
the same workdir resumes from the latest checkpoint and follows the same trajectory as an
uninterrupted run: batch k is a pure function of (seed, k) and the state is restored exactly.
"""

from __future__ import annotations

import json
import os
from collections import defaultdict
from pathlib import Path

import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp
from tqdm import tqdm

from configs.loader import config_to_json, load_config
from dgcmjax.training import allocator, device_pipeline, distributed, train_step
from dgcmjax.training.batches import AugmentConfig, PairSampler
from dgcmjax.training.distributed import Processes
from dgcmjax.training.loader import batches
from dgcmjax.training.train_step import TrainingError
from render.dataset import Dataset, open_dataset
from render.manifest import DatasetError
from render.tempfiles import replace_atomic

REPO = Path(__file__).resolve().parents[2]
SINGLE_PROCESS = Processes(count=1, index=0, started_by="single")


def dataset_dir(config: ml_collections.ConfigDict, workdir: Path) -> Path:
    if config.data.dir:
        path = Path(config.data.dir)
        return path if path.is_absolute() else REPO / path
    return workdir / "data"


def data_config_of(config: ml_collections.ConfigDict) -> ml_collections.ConfigDict:
    """The data config a training config names (with its overrides), checked against the model.

    Raises:
        TrainingError: the data's crop size is not the model's.
    """
    data_config = load_config(REPO / config.data.config, list(config.data.overrides))
    if data_config.crop_size != config.model.crop_size:
        raise TrainingError(
            f"the data config renders {data_config.crop_size} px crops but the model takes "
            f"{config.model.crop_size} px: set data.overrides ('--config.crop_size=...') or "
            "model.crop_size to agree"
        )
    return data_config


def ensure_dataset(config: ml_collections.ConfigDict, workdir: Path) -> Dataset:
    """Open the run's dataset, generating it first (render.generate) when it is absent."""
    from render.generate import generate

    root = dataset_dir(config, workdir)
    data_config = data_config_of(config)
    try:
        return open_dataset(root)
    except DatasetError:  # absent or unfinished: generate (resumes an unfinished one)
        print(f"generating the training data into {root} ({config.data.config})", flush=True)
        generate(data_config, root)
        return open_dataset(root)


def split_objects(ds: Dataset, holdout_per_class: int) -> tuple[list[int], list[int]]:
    """Train and held-out object indices: the last ``holdout_per_class`` instances of each class
    (by object id) are held out, when the class has more than that many."""
    by_class: dict[str, list[int]] = defaultdict(list)
    for k, name in enumerate(ds.class_names):
        by_class[name].append(k)
    train, held = [], []
    for members in by_class.values():
        members = sorted(members, key=lambda k: ds.object_ids[k])
        n = holdout_per_class if len(members) > holdout_per_class else 0
        train += members[: len(members) - n]
        held += members[len(members) - n :]
    return sorted(train), sorted(held)


def _image_grid(normals: np.ndarray, target: np.ndarray, pred: np.ndarray, mask: np.ndarray):
    """(3, H, W) uint8: rows of [input normals | true V | predicted V] for a few pairs."""
    rows = []
    for n, t, p, m in zip(normals, target, pred, mask, strict=True):
        tiles = [(x + 1) * 127.5 * m[..., None] for x in (n, t, p)]
        rows.append(np.concatenate(tiles, axis=1))
    grid = np.clip(np.concatenate(rows, axis=0), 0, 255).astype(np.uint8)
    return grid.transpose(2, 0, 1)


def host_sampler(
    config: ml_collections.ConfigDict, ds: Dataset, objects: list[int], processes: Processes
) -> tuple[PairSampler, tuple[range, range]]:
    """The host pipeline's sampler of ``objects`` and this process's positive and negative rows."""
    augment = AugmentConfig(config.occlusion_max, config.noise_sigma)
    sampler = PairSampler(
        ds, objects, config.batch_positive, config.batch_negative, config.seed, augment
    )
    rows = (
        distributed.local_rows(config.batch_positive, processes),
        distributed.local_rows(config.batch_negative, processes),
    )
    return sampler, rows


class Logger:
    def __init__(self, workdir: Path) -> None:
        from tensorboardX import SummaryWriter

        self.tb = SummaryWriter(str(workdir / "tb"))
        self.jsonl = open(workdir / "metrics.jsonl", "a")  # noqa: SIM115

    def scalars(self, step: int, values: dict[str, float], prefix: str = "") -> None:
        for key, value in values.items():
            self.tb.add_scalar(f"{prefix}{key}", float(value), step)
        row = {"step": step, **{f"{prefix}{k}": float(v) for k, v in values.items()}}
        self.jsonl.write(json.dumps(row) + "\n")
        self.jsonl.flush()

    def close(self) -> None:
        self.tb.close()
        self.jsonl.close()


def train(
    config: ml_collections.ConfigDict,
    workdir: str | os.PathLike,
    num_devices: int | None = None,
    show_progress: bool = True,
    processes: Processes = SINGLE_PROCESS,
) -> dict:
    """Train (or resume) ``config`` in ``workdir``; returns the last logged metrics (process 0;
    the other processes of a multi-process run return an empty dict).

    Every process of a multi-process run calls this with the same arguments: each builds its own
    rows of every batch, process 0 alone writes the dataset, logs and the progress bar, and all
    take part in every step and checkpoint."""
    workdir = Path(workdir).resolve()
    mesh = train_step.device_mesh(num_devices)
    train_step.check_batch_divides(config, mesh.devices.size)
    stats = train_step.batch_norm_stats(config)
    train_step.check_workdir(workdir, config, processes.count)
    main = processes.is_main
    say = print if main else _silent
    if main:
        workdir.mkdir(parents=True, exist_ok=True)
        replace_atomic(workdir / "config.json", config_to_json(config).encode())
    ds = ensure_dataset(config, workdir) if main else None  # made once, by process 0
    distributed.barrier("dataset")
    if ds is None:
        ds = ensure_dataset(config, workdir)
    train_objects, held_objects = split_objects(ds, config.holdout_per_class)
    pipeline, plan = device_pipeline.choose(config, ds, train_objects, mesh.devices.size)
    train_step.check_pipeline(workdir, pipeline, mesh.devices.size)
    graphdef, eval_graphdef, state, optimizer = train_step.build(config)
    windows = None
    if pipeline == "device":
        windows = device_pipeline.WindowLoader(config, ds, plan, mesh)
        count = len(plan.windows)
        say(
            f"pairs made on the device: {plan.bytes_per_device / 2**20:.1f} MiB of views a "
            "device" + (f", {count} windows of {plan.window_steps} steps" if count > 1 else ""),
            flush=True,
        )
    else:
        sampler, rows = host_sampler(config, ds, train_objects, processes)
        host_step = train_step.make_step(graphdef, optimizer, mesh, stats=stats)
    replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())
    state = jax.device_put(state, replicated)

    manager = ocp.CheckpointManager(
        workdir / "checkpoints",
        options=ocp.CheckpointManagerOptions(max_to_keep=config.keep_checkpoints, create=True),
    )
    start = 0
    if manager.latest_step() is not None:
        start = int(manager.latest_step())
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, state)
        state = manager.restore(start, args=ocp.args.StandardRestore(abstract))
        say(f"resumed {workdir} at step {start}", flush=True)
    n_params = sum(x.size for x in jax.tree.leaves(state["params"]))
    init = (
        f"ResNet part initialised from ImageNet weights {config.imagenet_weights}"
        if config.imagenet_weights
        else "random initialisation (no ImageNet weights given)"
    )
    say(
        f"DGCM-Net {n_params / 1e6:.2f} M parameters, {init}, {mesh.devices.size} device(s) "
        f"in {processes.count} process{'es' if processes.count > 1 else ''}, "
        f"{allocator.loaded_allocator()} malloc, "
        f"{len(train_objects)} training / {len(held_objects)} held-out objects",
        flush=True,
    )

    logger = Logger(workdir) if main else None
    eval_fn = train_step.make_eval(eval_graphdef)
    encode_fn = train_step.make_encode(eval_graphdef)
    # Held-out evaluation runs on process 0 alone: the others need neither sampler nor views.
    held_sampler = (
        PairSampler(
            ds,
            held_objects,
            config.batch_positive,
            config.batch_negative,
            config.seed + 1,
            augment=None,
        )
        if held_objects and main
        else None
    )
    held_views = None
    if held_sampler is not None:
        rng = np.random.default_rng(config.seed + 2)
        pool = np.concatenate([held_sampler.views[k] for k in held_objects])
        picks = rng.choice(pool, size=min(config.retrieval_views, len(pool)), replace=False)
        held_views = [ds[int(i)] for i in sorted(picks)]
    pairs = config.batch_positive + config.batch_negative
    timer = train_step.StepTimer()
    logged = start  # the step of the last log line
    last: dict = {}
    bar = tqdm(
        total=config.steps,
        initial=start,
        desc="train",
        unit="step",
        disable=not (show_progress and main),
    )
    if main:  # how this run makes its batches, for a resume to keep (train_step.check_pipeline)
        run = {"processes": processes.count, "input_pipeline": pipeline}
        if pipeline == "device":
            run["devices"] = int(mesh.devices.size)
        replace_atomic(workdir / train_step.RUN_FILE, json.dumps(run).encode())
    if pipeline == "device":
        views = windows.views(start)
        device_step = device_pipeline.make_device_step(
            graphdef, optimizer, mesh, views, config.seed, stats
        )
        steps = ((k, None) for k in range(start, config.steps))
    else:
        steps = batches(sampler, start, config.loader_workers, *rows)
    try:
        for step, batch in steps:
            if step >= config.steps:
                break
            if batch is None:
                state, metrics = device_step(state, windows.views(step).arrays)
            else:
                state, metrics = host_step(state, train_step.shard_batch(batch.arrays(), mesh))
            done = step + 1
            if done % config.log_every == 0 or done == config.steps:
                metrics = {k: float(distributed.local_value(v)) for k, v in metrics.items()}
                if not train_step.finite(metrics["loss"]):
                    raise TrainingError(
                        f"the loss became {metrics['loss']} at step {done}: training diverged; "
                        f"the last good checkpoint (step {manager.latest_step()}) is kept. Lower "
                        "config.lr or check the data"
                    )
                timer.tick(pairs * (done - logged))
                logged = done
                metrics["pairs_per_s"] = timer.rate()
                metrics["learning_rate"] = float(train_step.learning_rate(config)(done))
                if logger is not None:
                    logger.scalars(done, metrics, "train/")
                bar.set_postfix(loss=f"{metrics['loss']:.3f}")
                last = metrics
            evaluate_now = done % config.eval_every == 0 or done == config.steps
            if held_sampler is not None and evaluate_now:
                last |= evaluate(
                    config, state, held_sampler, held_views, eval_fn, encode_fn, logger, done
                )
            if done % config.checkpoint_every == 0 or done == config.steps:
                manager.save(done, args=ocp.args.StandardSave(state))
            bar.update(1)
    finally:
        if windows is not None:
            windows.close()
        bar.close()
        manager.wait_until_finished()
        manager.close()
        if logger is not None:
            logger.close()
    return last if main else {}


def _silent(*args: object, **kwargs: object) -> None:
    """``print`` for the processes other than process 0."""


def evaluate(config, state, sampler, views, eval_fn, encode_fn, logger: Logger, step: int) -> dict:
    """Held-out metrics: VD-NOC error, pair distances, retrieval accuracy, and a picture."""
    state = {k: jax.tree.map(distributed.local_value, state[k]) for k in ("params", "batch_stats")}
    totals: dict[str, float] = defaultdict(float)
    first = None
    for k in range(config.eval_batches):
        batch = sampler.batch(k)
        arrays = {key: jax.numpy.asarray(v) for key, v in batch.arrays().items()}
        metrics, pred = eval_fn(state["params"], state["batch_stats"], arrays)
        for key, value in jax.device_get(metrics).items():
            totals[key] += float(value) / config.eval_batches
        if first is None:
            first = (batch, np.asarray(pred))
    normals = np.stack([v["normals"] for v in views])
    descriptors = np.asarray(encode_fn(state["params"], state["batch_stats"], normals))
    totals["retrieval_accuracy"] = train_step.retrieval_accuracy(descriptors, views)
    logger.scalars(step, totals, "heldout/")
    batch, pred = first
    n = min(4, len(pred))
    logger.tb.add_image(
        "heldout/vdnoc_true_vs_predicted",
        _image_grid(batch.normals_i[:n], batch.target[:n], pred[:n], batch.mask_i[:n]),
        step,
    )
    return {f"heldout/{k}": v for k, v in totals.items()}
