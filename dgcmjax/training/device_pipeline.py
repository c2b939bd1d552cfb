"""Training pairs made on the devices: each device holds a share of the views and builds its rows.

The training objects are dealt round-robin into one share per device of the ``("data",)`` mesh
(:func:`.device_views.share_objects`); each process decodes the shares of its own devices once
(:func:`.device_views.decode_share`) and puts them there. Every step then builds batch
``state["step"]`` inside the jitted step: under ``shard_map``, device d draws its block of
positive and negative rows from its own share (:func:`.device_pairs.build_rows`), and the
update takes the batch where it lies, so no batch crosses from host to device and no row
between devices. Batches depend on the number of devices (the shares), not on how they are
spread over processes: 2 processes x 4 devices build what 1 x 8 builds.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
from flax import nnx
from jax.experimental import multihost_utils
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from dgcmjax.network import xla_cpu
from dgcmjax.training import device_pairs, device_views, train_step
from dgcmjax.training.device_pairs import PairRecipe
from dgcmjax.training.train_step import TrainingError
from render.dataset import Dataset

PIPELINES = ("auto", "device", "host")
SOURCES = ("positive_sources", "negative_sources")  # (rows, 2) global view numbers of (i, e)


@dataclasses.dataclass(frozen=True)
class DeviceViews:
    """The shares of views on the mesh: every array has a leading share axis, split over data."""

    arrays: dict[str, jax.Array]
    recipe: PairRecipe
    bytes_per_device: int  # the largest share's bytes, padding included

    @property
    def num_shares(self) -> int:
        return int(self.arrays["num_objects"].shape[0])


def estimated_bytes(ds: Dataset, objects: list[int], shares: int) -> int:
    """Bytes the largest share's images and numbers take (partners not counted), from the
    dataset's metadata alone."""
    by_object = device_views.views_of_objects(ds, objects)
    per_share = [
        sum(len(by_object[k]) for k in share)
        for share in device_views.share_objects(objects, shares)
    ]
    return max(per_share) * device_views.view_bytes(ds.size)


def choose(config: ml_collections.ConfigDict, ds: Dataset, objects: list[int], shares: int) -> str:
    """``config.input_pipeline`` resolved: "auto" is "device" when every device's share of the
    objects holds at least two (a negative needs another object) and fits the budget.

    Raises:
        TrainingError: an unknown pipeline, or "device" asked for views over the budget.
    """
    asked = config.get("input_pipeline", "host")
    if asked not in PIPELINES:
        raise TrainingError(
            f"config.input_pipeline = {asked!r} is not one of {', '.join(PIPELINES)}"
        )
    if asked == "host":
        return "host"
    too_few = min(len(s) for s in device_views.share_objects(objects, shares)) < 2
    if too_few and asked == "auto":
        return "host"  # put_views says why when "device" is asked for
    budget = int(config.get("device_dataset_bytes", 0))
    need = estimated_bytes(ds, objects, shares)
    if need <= budget:
        return "device"
    if asked == "device":
        raise TrainingError(
            f"the training views take {need / 2**30:.2f} GiB a device, over "
            f"config.device_dataset_bytes = {budget / 2**30:.2f} GiB: raise the budget if the "
            "devices have the memory, spread the run over more devices, or set "
            "config.input_pipeline = 'host'"
        )
    return "host"


def recipe_of(config: ml_collections.ConfigDict, ds: Dataset, longest_list: int) -> PairRecipe:
    return PairRecipe(
        positives=config.batch_positive,
        negatives=config.batch_negative,
        crop_size=ds.size,
        depth_resolution_m=ds.depth_resolution_m,
        occlusion_max=config.occlusion_max,
        noise_sigma=config.noise_sigma,
        search_steps=max(1, int(longest_list).bit_length()),
    )


def put_views(
    config: ml_collections.ConfigDict, ds: Dataset, objects: list[int], mesh: jax.sharding.Mesh
) -> DeviceViews:
    """Decode this process's shares of ``objects`` and put them on its devices of ``mesh``."""
    devices = list(mesh.devices.flat)
    shares = device_views.share_objects(objects, len(devices))
    small = [k for k, s in enumerate(shares) if len(s) < 2]
    if small:
        raise TrainingError(
            f"{len(objects)} training objects leave device {small[0]}'s share with fewer than "
            f"two objects (objects are dealt one share a device, {len(devices)} devices): train "
            "on more objects or fewer devices, or set config.input_pipeline = 'host'"
        )
    mine = [k for k, d in enumerate(devices) if d.process_index == jax.process_index()]
    local = [device_views.decode_share(ds, shares[k]) for k in mine]
    stacked = device_views.padded(local)
    # Every process pads to the largest share of all, and the partner search to the longest list.
    sizes = np.array([v.shape[1] if v.ndim > 1 else 0 for _, v in sorted(stacked.items())])
    lists = max(int(np.diff(s.partner_offsets).max(initial=1)) for s in local)
    both = np.concatenate([sizes, [lists]])
    if jax.process_count() > 1:
        both = np.asarray(multihost_utils.process_allgather(both)).reshape(-1, len(both)).max(0)
    sizes, lists = both[:-1], int(both[-1])
    sharding = NamedSharding(mesh, P("data"))
    arrays = {}
    for (name, value), size in zip(sorted(stacked.items()), sizes, strict=True):
        if value.ndim > 1 and value.shape[1] < size:
            pad = [(0, 0), (0, int(size) - value.shape[1])] + [(0, 0)] * (value.ndim - 2)
            value = np.pad(value, pad)
        shape = (len(devices), *value.shape[1:])
        arrays[name] = jax.make_array_from_process_local_data(sharding, value, shape)
    per_device = sum(int(np.prod(a.shape[1:])) * a.dtype.itemsize for a in arrays.values())
    return DeviceViews(arrays, recipe_of(config, ds, lists), per_device)


def _local_rows(views: dict[str, jax.Array], seed, step, recipe: PairRecipe, shares: int):
    """This device's block of rows of batch ``step`` (inside ``shard_map``)."""
    share = {k: v[0] for k, v in views.items()}
    d = jax.lax.axis_index("data")
    p, n = recipe.positives // shares, recipe.negatives // shares
    rows = device_pairs.build_rows(
        share,
        seed,
        step,
        d * p + jnp.arange(p),
        d * n + jnp.arange(n),
        recipe,
    )
    offset = d * share["depth_q"].shape[0]  # share view index -> a global view number
    for key in SOURCES:
        rows[key] = rows[key] + offset
    return rows


def make_batch_fn(mesh: jax.sharding.Mesh, recipe: PairRecipe, shares: int):
    """``(views, seed, step) -> batch`` (rows sharded over ``data``), the pipeline alone."""
    specs = P("data")
    build = jax.shard_map(
        functools.partial(_local_rows, recipe=recipe, shares=shares),
        mesh=mesh,
        in_specs=(specs, P(), P()),
        out_specs=specs,
        check_vma=False,
    )
    return build


def make_device_step(
    graphdef: nnx.GraphDef,
    optimizer: optax.GradientTransformation,
    mesh: jax.sharding.Mesh,
    views: DeviceViews,
    seed: int,
):
    """The jitted ``(state, views) -> (state, metrics)``: batch ``state["step"]`` built on the
    devices, then :func:`dgcmjax.training.train_step` 's update; state donated."""
    shares = views.num_shares
    build = make_batch_fn(mesh, views.recipe, shares)
    replicated = NamedSharding(mesh, P())
    data = NamedSharding(mesh, P("data"))

    def step(state, arrays):
        batch = build(arrays, jnp.asarray(seed, jnp.uint32), state["step"])
        for key in SOURCES:
            batch.pop(key)
        return train_step._update(graphdef, optimizer, state, batch, groups=shares)

    return xla_cpu.jit(
        step,
        in_shardings=(replicated, data),
        out_shardings=(replicated, replicated),
        donate_argnums=0,
    )


def make_pipeline_fn(mesh: jax.sharding.Mesh, views: DeviceViews, seed: int):
    """The jitted ``(views, step) -> batch``: what the step consumes, for tests and benchmarks."""
    build = make_batch_fn(mesh, views.recipe, views.num_shares)
    return jax.jit(lambda arrays, step: build(arrays, jnp.asarray(seed, jnp.uint32), step))
