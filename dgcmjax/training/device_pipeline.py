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

import concurrent.futures
import dataclasses
import functools

import jax
import jax.numpy as jnp
import ml_collections
import optax
from flax import nnx
from jax.sharding import NamedSharding
from jax.sharding import PartitionSpec as P

from dgcmjax.network import xla_cpu
from dgcmjax.training import device_pairs, device_views, train_step
from dgcmjax.training.device_pairs import PairRecipe
from dgcmjax.training.train_step import TrainingError
from render.dataset import Dataset

PIPELINES = ("auto", "device", "host")
ADDED_BUDGET = 16 * 2**30  # device_dataset_bytes of a config without the field
SOURCES = ("positive_sources", "negative_sources")  # (rows, 2) global view numbers of (i, e)


@dataclasses.dataclass(frozen=True)
class DeviceViews:
    """The shares of views on the mesh: every array has a leading share axis, split over data."""

    arrays: dict[str, jax.Array]
    recipe: PairRecipe
    bytes_per_device: int  # a window's bytes on a device, padding included (ViewPlan's)

    @property
    def num_shares(self) -> int:
        return int(self.arrays["num_objects"].shape[0])


@dataclasses.dataclass(frozen=True)
class ViewPlan:
    """Which objects each device holds in each window, and the sizes every window pads to.

    The rule: each device's share of the objects (dealt round-robin, sorted) is dealt again
    round-robin into W windows, W the fewest for which a window fits half the budget (the next
    one is prefetched beside it), one window when the whole share fits the budget. Batch k draws
    from window ``(k // window_steps) % W``, so it stays a pure function of (seed, k).
    """

    windows: tuple[tuple[tuple[int, ...], ...], ...]  # [window][device] -> object indices
    sizes: device_views.ShareSizes
    window_steps: int  # steps trained on one window before the next
    bytes_per_device: int  # a window's bytes on a device, padding included

    def window_of(self, step: int) -> int:
        return (step // self.window_steps) % len(self.windows)


def padded_bytes(sizes: device_views.ShareSizes, crop_size: int) -> int:
    """Bytes of one device's window padded to ``sizes`` (images, numbers and partner lists)."""
    per_view = device_views.view_bytes(crop_size) + 4 * 4  # offsets, self, anchors, sample
    return sizes.views * per_view + 4 * sizes.partners + 5 * 4 * sizes.objects


def plan_views(config: ml_collections.ConfigDict, ds: Dataset, objects: list[int], devices: int):
    """The :class:`ViewPlan` of ``objects`` over ``devices`` within config.device_dataset_bytes.

    Raises:
        TrainingError: a share or window would hold fewer than two objects (a negative needs
            another object), or no window of whole objects fits the budget.
    """
    budget = int(config.get("device_dataset_bytes", ADDED_BUDGET))
    shares = device_views.share_objects(objects, devices)
    if min(len(s) for s in shares) < 2:
        raise TrainingError(
            f"{len(objects)} training objects leave a device's share with fewer than two "
            f"objects (objects are dealt one share a device, {devices} devices): train on more "
            "objects or fewer devices, or set config.input_pipeline = 'host'"
        )
    for count in range(1, min(len(s) for s in shares) // 2 + 1):
        windows = [[tuple(s[w::count]) for s in shares] for w in range(count)]
        sizes = device_views.share_sizes(ds, [s for window in windows for s in window])
        need = padded_bytes(sizes, ds.size)
        if need <= (budget if count == 1 else budget // 2):
            steps = int(config.get("window_steps", 1000))
            return ViewPlan(tuple(map(tuple, windows)), sizes, steps, need)
    raise TrainingError(
        f"the training views do not fit config.device_dataset_bytes = {budget / 2**30:.2f} GiB "
        "a device even as windows of two objects a device: raise the budget if the devices "
        "have the memory, spread the run over more devices, or set config.input_pipeline = "
        "'host'"
    )


def choose(
    config: ml_collections.ConfigDict, ds: Dataset, objects: list[int], devices: int
) -> tuple[str, ViewPlan | None]:
    """``config.input_pipeline`` resolved, with the device pipeline's plan: "auto" is "device"
    wherever :func:`plan_views` finds one, else "host".

    Raises:
        TrainingError: an unknown pipeline, or "device" where no plan exists.
    """
    asked = config.get("input_pipeline", "host")
    if asked not in PIPELINES:
        raise TrainingError(
            f"config.input_pipeline = {asked!r} is not one of {', '.join(PIPELINES)}"
        )
    if asked == "host":
        return "host", None
    try:
        return "device", plan_views(config, ds, objects, devices)
    except TrainingError:
        if asked == "device":
            raise
        return "host", None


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
    config: ml_collections.ConfigDict,
    ds: Dataset,
    plan: ViewPlan,
    window: int,
    mesh: jax.sharding.Mesh,
) -> DeviceViews:
    """Decode this process's shares of window ``window`` and put them on its devices."""
    devices = list(mesh.devices.flat)
    shares = plan.windows[window]
    mine = [k for k, d in enumerate(devices) if d.process_index == jax.process_index()]
    local = [device_views.decode_share(ds, shares[k]) for k in mine]
    stacked = device_views.padded(local, plan.sizes)
    sharding = NamedSharding(mesh, P("data"))
    arrays = {
        name: jax.make_array_from_process_local_data(
            sharding, value, (len(devices), *value.shape[1:])
        )
        for name, value in stacked.items()
    }
    recipe = recipe_of(config, ds, plan.sizes.longest_list)
    return DeviceViews(arrays, recipe, plan.bytes_per_device)


class WindowLoader:
    """The window a step draws from, the next one decoded and put on the devices meanwhile."""

    def __init__(self, config, ds: Dataset, plan: ViewPlan, mesh: jax.sharding.Mesh) -> None:
        self._load = functools.partial(put_views, config, ds, plan, mesh=mesh)
        self.plan = plan
        self._pool = (
            concurrent.futures.ThreadPoolExecutor(1, "views") if len(plan.windows) > 1 else None
        )
        self._current: tuple[int, DeviceViews] | None = None
        self._next: tuple[int, concurrent.futures.Future] | None = None

    def views(self, step: int) -> DeviceViews:
        """The views of ``step``'s window (blocking only when its prefetch is not done)."""
        w = self.plan.window_of(step)
        if self._current is None or self._current[0] != w:
            if self._next is not None and self._next[0] == w:
                self._current = (w, self._next[1].result())
            else:
                self._current = (w, self._load(window=w))
            if self._pool is not None:
                after = (w + 1) % len(self.plan.windows)
                self._next = (after, self._pool.submit(self._load, window=after))
        return self._current[1]

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)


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
    stats: str = "global",
):
    """The jitted ``(state, views) -> (state, metrics)``: batch ``state["step"]`` built on the
    devices, then :func:`dgcmjax.training.train_step` 's update; state donated. ``stats`` as
    :func:`dgcmjax.training.train_step.make_step`'s: with "device" each device builds its rows
    and updates from them under one ``shard_map``, the averages its only collectives."""
    shares = views.num_shares
    recipe = views.recipe
    replicated = NamedSharding(mesh, P())
    data = NamedSharding(mesh, P("data"))
    seed_u32 = jnp.asarray(seed, jnp.uint32)

    if stats == "device":

        def per_device(state, arrays):
            batch = _local_rows(arrays, seed_u32, state["step"], recipe, shares)
            for key in SOURCES:
                batch.pop(key)
            return train_step._update(
                graphdef, optimizer, state, batch, reduce=train_step.mean_over_devices
            )

        mapped = jax.shard_map(
            per_device, mesh=mesh, in_specs=(P(), P("data")), out_specs=(P(), P()), check_vma=False
        )
        return xla_cpu.jit(
            mapped,
            in_shardings=(replicated, data),
            out_shardings=(replicated, replicated),
            donate_argnums=0,
        )
    build = make_batch_fn(mesh, recipe, shares)

    def step(state, arrays):
        batch = build(arrays, seed_u32, state["step"])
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
