"""Training DGCM-Net: a pure, jitted, data-parallel step; orbax checkpoints; resumable runs.

The state is a pytree ``{"params", "batch_stats", "opt_state", "step"}``; the step is a pure
function ``(state, batch) -> (state, metrics)`` under ``jax.jit`` with the state donated. Data
parallelism: the batch is sharded over a 1-D device mesh ``("data",)`` and the state replicated,
so XLA inserts the gradient all-reduce (and batch norm sees the global batch: any device count
computes the same step). :func:`make_sharded_step` runs the same loss under ``jax.shard_map``
with an explicit ``lax.pmean`` over the named axis, the pmap-style formulation.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from flax import nnx
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from dgcmjax.network import grouped, xla_cpu
from dgcmjax.network.flax_model import DGCMNet, ModelConfig
from dgcmjax.training import losses

State = dict[str, Any]
Batch = dict[str, jax.Array]


class TrainingError(RuntimeError):
    """A run that cannot go on (diverged, mismatched checkpoint, bad batch); says why."""


def model_config(config: ml_collections.ConfigDict) -> ModelConfig:
    m = config.model
    return ModelConfig(
        crop_size=m.crop_size,
        width=m.width,
        resnet_blocks=tuple(m.resnet_blocks),
        descriptor_dim=m.descriptor_dim,
        decoder_features=tuple(m.decoder_features),
    )


def learning_rate(config: ml_collections.ConfigDict) -> optax.Schedule:
    """``lr`` divided by ``lr_decay_factor`` every ``lr_decay_steps`` steps (paper: 10, 5 epochs).

    A staircase exponential decay: constant cost to build and to evaluate whatever ``steps``.
    """
    return optax.exponential_decay(
        init_value=config.lr,
        transition_steps=config.lr_decay_steps,
        decay_rate=1.0 / config.lr_decay_factor,
        staircase=True,
    )


def build(config: ml_collections.ConfigDict, init_weights: bool = True):
    """Train and eval graph definitions, the initial state and the optimizer.

    With ``init_weights`` and ``config.imagenet_weights`` set, the ResNet part starts from that
    file (dgcmjax.imagenet); otherwise everything is randomly initialised from ``config.seed``.
    Both graphs compute in ``config.compute_dtype`` (absent in older configs: float32); the
    state (parameters, batch statistics, optimizer state) is float32 whatever it is.
    """
    cfg = model_config(config)
    dtype = config.get("compute_dtype", ADDED_FIELDS["compute_dtype"])
    model = DGCMNet(cfg, rngs=nnx.Rngs(config.seed), dtype=dtype)
    graphdef, params, batch_stats = nnx.split(model, nnx.Param, nnx.BatchStat)
    weights = config.get("imagenet_weights", "")
    if init_weights and weights:
        from dgcmjax.network import imagenet

        imagenet.apply(params, batch_stats, imagenet.load(weights), cfg, source=weights)
    model.eval()
    eval_graphdef, _, _ = nnx.split(model, nnx.Param, nnx.BatchStat)
    optimizer = optax.adam(learning_rate(config))
    state = {
        "params": params,
        "batch_stats": batch_stats,
        "opt_state": optimizer.init(params),
        "step": jnp.zeros((), jnp.int32),
    }
    return graphdef, eval_graphdef, state, optimizer


def forward(model: DGCMNet, batch: Batch, groups: int = 1):
    """Descriptors of all pairs, negative labels, and V of the positives.

    Rows are the positives then the negatives, block by block over ``groups`` blocks (one per
    device of the data axis, :mod:`dgcmjax.network.grouped`): no row changes device."""
    positives, negatives = batch["target"].shape[0], batch["negative_i"].shape[0]
    normals_i = grouped.concat([batch["normals_i"], batch["negative_i"]], groups)
    normals_e = grouped.concat([batch["normals_e"], batch["negative_e"]], groups)
    f_i, f_e, v = model(normals_i, normals_e, batch["vdnoc_e"], decode=positives, groups=groups)
    negative = grouped.concat([jnp.zeros(positives), jnp.ones(negatives)], groups)
    return f_i, f_e, negative, v


def pair_metrics(model: DGCMNet, batch: Batch, groups: int = 1) -> tuple[dict, jax.Array]:
    """Eq. 2-4 terms, VD-NOC error and mean pair distances of a batch, and the predicted V."""
    f_i, f_e, neg, v = forward(model, batch, groups)
    metric = losses.contrastive_loss(f_i, f_e, neg)
    mask = batch["mask_i"]
    reconstruction = losses.reconstruction_loss(v, batch["target"], mask)
    d = losses.descriptor_distance(f_i, f_e)
    metrics = {
        "loss": losses.total_loss(metric, reconstruction),
        "loss_metric": metric,
        "loss_3d": reconstruction,
        # mean |V - V_gt| over object pixels, VD-NOC units
        "vdnoc_error": jnp.sum(jnp.abs(v - batch["target"]).mean(-1) * mask)
        / jnp.maximum(mask.sum(), 1),
        "distance_positive": jnp.sum(d * (1 - neg)) / jnp.maximum(jnp.sum(1 - neg), 1),
        "distance_negative": jnp.sum(d * neg) / jnp.maximum(jnp.sum(neg), 1),
    }
    return metrics, v


def loss_and_metrics(graphdef: nnx.GraphDef, params, batch_stats, batch: Batch, groups: int = 1):
    """Eq. 4 on a batch (see dgcmjax.training.batches.PairBatch), its metrics, new statistics."""
    # Fresh variable containers at this trace level (batch norm updates its statistics).
    batch_stats = jax.tree.map(lambda x: x, batch_stats)
    model = nnx.merge(graphdef, params, batch_stats)
    metrics, _ = pair_metrics(model, batch, groups)
    return metrics["loss"], (metrics, nnx.state(model, nnx.BatchStat))


def _update(
    graphdef,
    optimizer,
    state: State,
    batch: Batch,
    reduce: Callable[[Any], Any] = lambda x: x,
    groups: int = 1,
) -> tuple[State, dict]:
    loss_fn = functools.partial(loss_and_metrics, graphdef, groups=groups)
    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
    (_, (metrics, batch_stats)), grads = grad_fn(state["params"], state["batch_stats"], batch)
    grads, metrics, batch_stats = reduce((grads, metrics, batch_stats))
    updates, opt_state = optimizer.update(grads, state["opt_state"], state["params"])
    new = {
        "params": optax.apply_updates(state["params"], updates),
        "batch_stats": batch_stats,
        "opt_state": opt_state,
        "step": state["step"] + 1,
    }
    return new, metrics


BATCH_NORM_STATS = ("global", "device")  # config.batch_norm_stats: see make_step


def batch_norm_stats(config: ml_collections.ConfigDict) -> str:
    """``config.batch_norm_stats`` checked ("global" where the field is absent).

    Raises:
        TrainingError: another value.
    """
    value = config.get("batch_norm_stats", ADDED_FIELDS["batch_norm_stats"])
    if value not in BATCH_NORM_STATS:
        raise TrainingError(
            f"config.batch_norm_stats = {value!r} is not one of {', '.join(BATCH_NORM_STATS)}"
        )
    return value


def make_step(
    graphdef: nnx.GraphDef,
    optimizer: optax.GradientTransformation,
    mesh: jax.sharding.Mesh,
    cpu_tuned: bool = True,
    stats: str = "global",
):
    """The jitted data-parallel step ``(state, batch) -> (state, metrics)``; state donated.

    ``stats``: "global", batch norm normalises with the whole batch's statistics (one
    all-reduce a batch-norm layer, forward and backward; any device count computes the same
    step), or "device", with each device's rows' (:func:`make_sharded_step`: the gradients,
    statistics and metrics averaged once a step; the step depends on the device count).
    ``cpu_tuned``: compiled with :mod:`dgcmjax.network.xla_cpu`'s options (else XLA's defaults).
    """
    if stats == "device":
        return make_sharded_step(graphdef, optimizer, mesh, cpu_tuned)
    replicated = NamedSharding(mesh, P())
    data = NamedSharding(mesh, P("data"))
    return xla_cpu.jit(
        functools.partial(_update, graphdef, optimizer, groups=mesh.devices.size),
        cpu_tuned=cpu_tuned,
        in_shardings=(replicated, data),
        out_shardings=(replicated, replicated),
        donate_argnums=0,
    )


def mean_over_devices(tree):
    """``tree`` averaged over the ``data`` axis (inside ``shard_map``), as one contiguous buffer
    a dtype: an all-reduce of many operands pays each operand's round trip (gloo, between
    processes), one of the same values concatenated pays one."""
    leaves, treedef = jax.tree.flatten(tree)
    out = list(leaves)
    for dtype in dict.fromkeys(jnp.result_type(x) for x in leaves):
        group = [i for i, x in enumerate(leaves) if jnp.result_type(x) == dtype]
        flat = jax.lax.pmean(jnp.concatenate([jnp.ravel(leaves[i]) for i in group]), "data")
        start = 0
        for i in group:
            size = int(np.size(leaves[i]))
            out[i] = flat[start : start + size].reshape(np.shape(leaves[i]))
            start += size
    return jax.tree.unflatten(treedef, out)


def make_sharded_step(
    graphdef: nnx.GraphDef,
    optimizer: optax.GradientTransformation,
    mesh: jax.sharding.Mesh,
    cpu_tuned: bool = True,
):
    """The same update per device under ``jax.shard_map``: each device computes its shard's
    gradients and ``lax.pmean`` averages them (and metrics and batch statistics) over ``data``.

    Batch norm then normalises each device's shard with its own statistics, as ``pmap``
    training without synchronised batch norm does; the jitted step (:func:`make_step`) uses the
    global batch's.
    """
    per_device = functools.partial(_update, graphdef, optimizer, reduce=mean_over_devices)
    mapped = jax.shard_map(
        per_device, mesh=mesh, in_specs=(P(), P("data")), out_specs=(P(), P()), check_vma=False
    )
    return xla_cpu.jit(mapped, cpu_tuned=cpu_tuned, donate_argnums=0)


def device_mesh(num_devices: int | None = None) -> jax.sharding.Mesh:
    """A ``("data",)`` mesh of the first ``num_devices`` devices (default all, of every process),
    ordered by process, so that each process's devices are one contiguous block."""
    devices = sorted(jax.devices(), key=lambda d: (d.process_index, d.id))
    return jax.sharding.Mesh(np.array(devices[: num_devices or len(devices)]), ("data",))


def check_batch_divides(config: ml_collections.ConfigDict, devices: int) -> None:
    """The positive and the negative pairs must each split evenly over ``devices``."""
    for field in ("batch_positive", "batch_negative"):
        if config[field] % devices:
            raise TrainingError(
                f"config.{field} = {config[field]} pairs do not divide over {devices} devices: "
                "choose numbers of positive and of negative pairs (config.batch_positive, "
                "config.batch_negative) that are each a multiple of the device count"
            )


def shard_batch(batch: dict[str, np.ndarray], mesh: jax.sharding.Mesh) -> Batch:
    """Put this process's rows of a batch on the mesh, split along the first axis.

    With one process ``batch`` is the whole batch; with several, each process passes its own
    contiguous block of rows (:func:`dgcmjax.training.distributed.local_rows`) and the global
    array holds every process's rows in process order. The split must be even.
    """
    n = mesh.devices.size
    processes = jax.process_count()
    sharding = NamedSharding(mesh, P("data"))
    out = {}
    for key, value in batch.items():
        rows = value.shape[0] * processes
        if rows % n:
            raise TrainingError(
                f"batch field {key!r} has {rows} rows, which do not divide over {n} "
                "devices: choose numbers of positive and of negative pairs "
                "(config.batch_positive, config.batch_negative) that are each a multiple of the "
                "device count"
            )
        out[key] = jax.make_array_from_process_local_data(sharding, value, (rows, *value.shape[1:]))
    return out


# -- checkpoints --------------------------------------------------------------------------------
RESUMABLE_FIELDS = (
    "steps",
    "log_every",
    "eval_every",
    "checkpoint_every",
    "keep_checkpoints",
    "loader_workers",
)
# Fields added after workdirs were made, with the value that keeps such a run as it was: an
# older config.json without one is read as holding it.
ADDED_FIELDS = {
    "compute_dtype": "float32",
    "input_pipeline": "host",
    "device_dataset_bytes": 16 * 2**30,
    "window_steps": 1000,
    "batch_norm_stats": "global",
}


def config_fingerprint(config: ml_collections.ConfigDict) -> dict:
    """The config without the fields a resumed run may change (how long, how often)."""
    d = json.loads(json.dumps(config.to_dict(), default=list))
    return {k: v for k, v in d.items() if k not in RESUMABLE_FIELDS}


RUN_FILE = "run.json"  # how a workdir's run is laid out: {"processes": N}


def has_checkpoints(workdir: Path) -> bool:
    """Whether ``workdir`` holds a checkpoint to resume from (orbax's ``checkpoints/<step>``)."""
    return any(p.name.isdigit() for p in (workdir / "checkpoints").glob("*"))


def check_workdir(workdir: Path, config: ml_collections.ConfigDict, processes: int) -> None:
    """Refuse to resume a workdir's checkpoints with another config or another process count.

    A workdir without checkpoints has nothing to resume and is taken over by any config. Called
    before any data is generated or anything compiled."""
    if not has_checkpoints(workdir):
        return
    path = workdir / "config.json"
    if path.is_file():
        old = {**ADDED_FIELDS, **json.loads(path.read_text())}
        new = config_fingerprint(config)
        old_fp = {k: v for k, v in old.items() if k not in RESUMABLE_FIELDS}
        if old_fp != new:
            fields = sorted(k for k in set(old_fp) | set(new) if old_fp.get(k) != new.get(k))
            raise TrainingError(
                f"{workdir} holds checkpoints of another config (fields differ: {fields}); use a "
                "new --workdir, or the config it was made with (only "
                f"{', '.join(RESUMABLE_FIELDS)} may change on resume)"
            )
    run = workdir / RUN_FILE
    made_by = json.loads(run.read_text())["processes"] if run.is_file() else 1
    if made_by != processes:
        raise TrainingError(
            f"{workdir} was trained by {made_by} processes and this run has {processes}: resume "
            f"it with --num-processes {made_by} (each process builds its own rows of a batch), or "
            "use a new --workdir"
        )


def check_pipeline(workdir: Path, pipeline: str, devices: int) -> None:
    """Refuse to resume a workdir's checkpoints with batches made another way: by the other
    pipeline, or on the device by another number of devices (each holds a share of the views)."""
    run = workdir / RUN_FILE
    if not has_checkpoints(workdir) or not run.is_file():
        return
    made = json.loads(run.read_text())
    before = made.get("input_pipeline", "host")
    if before != pipeline:
        raise TrainingError(
            f"{workdir} was trained with pairs made by the {before} pipeline and this run's "
            f"would be made by the {pipeline} one: resume it with "
            f"--config.input_pipeline={before}, or use a new --workdir"
        )
    if pipeline == "device" and made.get("devices", devices) != devices:
        raise TrainingError(
            f"{workdir} was trained with pairs made on {made['devices']} devices (a share of "
            f"the views each) and this run has {devices}: resume it on {made['devices']} "
            "devices, or use a new --workdir"
        )


def finite(x: float) -> bool:
    return math.isfinite(float(x))


@dataclasses.dataclass
class StepTimer:
    pairs: int = 0
    seconds: float = 0.0
    _t: float = dataclasses.field(default_factory=time.perf_counter)

    def tick(self, pairs: int) -> None:
        now = time.perf_counter()
        self.seconds += now - self._t
        self._t = now
        self.pairs += pairs

    def rate(self) -> float:
        rate = self.pairs / self.seconds if self.seconds > 0 else 0.0
        self.pairs, self.seconds = 0, 0.0
        return rate


# -- evaluation ---------------------------------------------------------------------------------
def make_eval(eval_graphdef: nnx.GraphDef):
    """Jitted ``(params, batch_stats, batch) -> (metrics, predicted V)`` with running averages."""

    def evaluate(params, batch_stats, batch: Batch):
        return pair_metrics(nnx.merge(eval_graphdef, params, batch_stats), batch)

    return xla_cpu.jit(evaluate)


def make_encode(eval_graphdef: nnx.GraphDef):
    def encode(params, batch_stats, normals):
        return nnx.merge(eval_graphdef, params, batch_stats).encode(normals)

    return xla_cpu.jit(encode)


def retrieval_accuracy(descriptors: np.ndarray, views: list[dict]) -> float:
    """Fraction of views whose nearest other view (descriptor distance) forms a positive pair."""
    from render.pairs import is_positive_pair

    d = np.linalg.norm(descriptors[:, None] - descriptors[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    nearest = d.argmin(axis=1)
    return float(
        np.mean([is_positive_pair(v, views[j]) for v, j in zip(views, nearest, strict=True)])
    )
