"""Pair batches built inside ``jax.jit`` from a share of views (:mod:`.device_views`).

The host sampler's rules (:mod:`dgcmjax.training.batches`) as array code, one row at a time under
``vmap``. Row ``r`` of kind ``kind`` (0 positive, 1 negative) of batch ``k`` draws from
``fold_in(fold_in(fold_in(key(seed), k), kind), r)`` alone, so a batch is a pure function of
(views, seed, k) and any rows of it are built alone.

- Positive: an object uniform among those with a positive pair, an anchor view uniform among its
  views that have a partner, the partner uniform among the anchor's partners.
- Negative: an object and a view uniform; with probability one half a same-object view uniform
  among those that are not partners (when there is one), else another object's view uniform.
- The target V_{i;e}: :func:`render.pairs.target_vdnoc`'s arithmetic in float32.
- Augmentation per image: a half-plane occluder hiding round(U(0, occlusion_max) n) of its n
  object pixels (those furthest along a random direction), zeroing normals and VD-NOC there
  (for i: normals and target); Gaussian noise of sigma ``noise_sigma`` on the visible object
  pixels of the network's inputs (normals, VD-NOC).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from scipy import special

Array = jax.Array
Views = dict[str, Array]


@dataclasses.dataclass(frozen=True)
class PairRecipe:
    """What a batch holds and how it is augmented (static under jit)."""

    positives: int  # positive pairs of the whole batch
    negatives: int  # negative pairs of the whole batch
    crop_size: int  # S, px
    depth_resolution_m: float  # metres per unit of the stored depth
    occlusion_max: float = 0.25  # occluded fraction U(0, occlusion_max) of an image's object pixels
    noise_sigma: float = 0.01  # Gaussian noise on normals and VD-NOC inputs
    search_steps: int = 16  # binary-search steps over a partner list: 2^steps > longest list


def row_key(seed: int | Array, step: int | Array, kind: int, row: Array) -> Array:
    """The random stream of one row of one batch."""
    key = jax.random.fold_in(jax.random.key(seed), step)
    return jax.random.fold_in(jax.random.fold_in(key, kind), row)


def _pick(key: Array, count: Array) -> Array:
    """A uniform integer in ``[0, count)`` (``count >= 1``)."""
    return jax.random.randint(key, (), 0, jnp.maximum(count, 1))


def _times(points: Array, R: Array) -> Array:
    """``points @ R`` for (..., 3) points and a (3, 3) R, as three multiply-adds a coordinate:
    elementwise work that fuses with its neighbours, where a batched 3 x 3 dot does not."""
    return points[..., 0:1] * R[0] + points[..., 1:2] * R[1] + points[..., 2:3] * R[2]


def decode_view(views: Views, v: Array, recipe: PairRecipe) -> dict[str, Array]:
    """Images of view ``v``: normals, VD-NOC, canonical coordinates (S, S, 3) and the mask."""
    S = recipe.crop_size
    q = views["depth_q"][v]
    mask = q > 0
    depth = q.astype(jnp.float32) * jnp.float32(recipe.depth_resolution_m)
    fx, fy, cx, cy = (views["intrinsics"][v, k] for k in range(4))
    pixel = jnp.arange(S, dtype=jnp.float32) + 0.5  # pixel centres
    x = ((pixel - cx) / fx)[None, :] * depth
    y = ((pixel - cy) / fy)[:, None] * depth
    points = jnp.stack([x, y, depth], axis=-1)
    m = mask[..., None]
    flip = jnp.array([1.0, 1.0, -1.0], jnp.float32)
    vdnoc = (points - views["center"][v]) / views["extent"][v] * flip
    pose = views["pose"][v]
    canonical = _times(points - pose[:, 3], pose[:, :3]) / views["scale"][v]
    return {
        "normals": jnp.where(m, views["normals_q"][v].astype(jnp.float32) / 127.0, 0.0),
        "vdnoc": jnp.where(m, vdnoc, 0.0),
        "canonical": jnp.where(m, canonical, 0.0),
        "mask": mask,
    }


def target(views: Views, i: dict[str, Array], e: Array) -> Array:
    """V_{i;e} (S, S, 3): i's canonical coordinates through e's pose, scale and normalisation."""
    pose = views["pose"][e]
    X_e = _times(i["canonical"] * views["scale"][e], pose[:, :3].T) + pose[:, 3]
    flip = jnp.array([1.0, 1.0, -1.0], jnp.float32)
    v = (X_e - views["center"][e]) / views["extent"][e] * flip
    return jnp.where(i["mask"][..., None], v, 0.0)


ALONG_SCALE = 2**18  # fixed-point units a pixel of ``along``: exact integer arithmetic


def occluder(key: Array, mask: Array, max_fraction: float) -> tuple[Array, Array]:
    """(S, S) bool pixels of ``mask`` a half-plane hides, and the fraction drawn for it.

    The half-plane holds the ``count`` = round(fraction n) pixels furthest along a random
    direction, ``along = col cos + row sin`` (px), as the host's sort finds them; here its edge is
    the count-th largest ``along`` found by bisection. ``along`` is fixed-point (1 / 2^18 px, the
    direction rounded to 4e-6 rad) so that every comparison is exact: XLA may compute a mask
    again inside each fusion that reads it, and float rounding contracted differently there
    would disagree at the edge. Each bisection step counts in O(S): along the lines of pixels
    most nearly parallel to the direction (rows when |cos| >= |sin|, else columns), the pixels
    past the edge are a suffix, read from a table of suffix counts. Pixels tied exactly at the
    edge are hidden together.
    """
    k_fraction, k_angle = jax.random.split(key)
    fraction = jax.random.uniform(k_fraction, (), jnp.float32, 0.0, max_fraction)
    count = jnp.round(fraction * mask.sum()).astype(jnp.int32)
    angle = jax.random.uniform(k_angle, (), jnp.float32, 0.0, 2 * jnp.pi)
    S = mask.shape[0]
    if 4 * S * ALONG_SCALE >= 2**31:
        raise ValueError(f"crops of {S} px overflow the occluder's int32 fixed point")
    cos = jnp.round(jnp.cos(angle) * ALONG_SCALE).astype(jnp.int32)
    sin = jnp.round(jnp.sin(angle) * ALONG_SCALE).astype(jnp.int32)
    # Lines along the dominant axis: along = j * a + i * b on line i at position j, |a| >= |b|.
    rows_first = jnp.abs(cos) >= jnp.abs(sin)
    lines = jnp.where(rows_first, mask, mask.T)
    a, b = jnp.where(rows_first, cos, sin), jnp.where(rows_first, sin, cos)
    lines = jnp.where(a < 0, lines[:, ::-1], lines)  # positions counted against the direction
    offset = jnp.where(a < 0, (S - 1) * a, 0)  # along = j |a| + i b + offset on flipped lines
    # Pixels at >= j, as a product with a triangle of ones: a quarter of a reversed cumsum's
    # cost on a CPU, and exact at any matmul precision (0/1 terms, sums <= S).
    at_or_after = jnp.tril(jnp.ones((S, S), jnp.float32))
    suffix = jnp.dot(lines.astype(jnp.float32), at_or_after).astype(jnp.int32)
    suffix = jnp.concatenate([suffix, jnp.zeros((S, 1), jnp.int32)], axis=1)
    line = jnp.arange(S, dtype=jnp.int32)

    def at_or_above(t):
        first = -((line * b + offset - t) // jnp.abs(a))  # ceil((t - i b - offset) / |a|)
        return suffix[line, jnp.clip(first, 0, S)].sum()

    def halve(_, bounds):  # invariant: at least `count` pixels at or above lo, fewer at hi
        lo, hi = bounds
        mid = lo + (hi - lo) // 2
        enough = at_or_above(mid) >= count
        return jnp.where(enough, mid, lo), jnp.where(enough, hi, mid)

    reach = jnp.int32(2 * S * ALONG_SCALE)  # |along| < sqrt(2) S
    steps = (4 * S * ALONG_SCALE - 1).bit_length()  # halvings of the 2 reach wide bracket to 1
    lo, _ = jax.lax.fori_loop(0, steps, halve, (-reach, reach))
    rows, cols = jnp.meshgrid(line, line, indexing="ij")
    along = cols * cos + rows * sin
    return mask & (along >= lo) & (count > 0), fraction


@functools.cache
def _gaussian_quantiles(levels: int = 2**16) -> np.ndarray:
    """Standard normal quantiles at the midpoints of ``levels`` equal-probability bins."""
    return special.ndtri((np.arange(levels) + 0.5) / levels).astype(np.float32)


def _mix32(x: Array) -> Array:
    """Wellons' lowbias32: a bijection of uint32 in which every input bit flips about half of the
    output bits (hash-prospector, bias 0.17)."""
    x = x ^ (x >> 16)
    x = x * jnp.uint32(0x7FEB352D)
    x = x ^ (x >> 15)
    x = x * jnp.uint32(0x846CA68B)
    return x ^ (x >> 16)


def hashed_bits(key: Array, n: int) -> Array:
    """(n,) uint32 words of ``key``'s stream: a counter hashed twice under two threefry words of
    the key, ``mix(mix(i ^ k0) + k1)``. A tenth of threefry's cost a word on a CPU (13x measured):
    for the noise, the pipeline's largest draw, where threefry's strength buys nothing."""
    k0, k1 = jax.random.bits(key, (2,), jnp.uint32)
    return _mix32(_mix32(jnp.arange(n, dtype=jnp.uint32) ^ k0) + k1)


def gaussian(key: Array, shape: tuple[int, ...]) -> Array:
    """Standard normal samples by inverse-CDF table: two 16-bit uniforms from each word of
    :func:`hashed_bits` index 2^16 quantiles (the tails beyond 4.3 sigma are cut; variance within
    1e-3 of 1). A table lookup costs a fraction of ``jax.random.normal``'s erfinv on a CPU.
    """
    n = math.prod(shape)
    bits = hashed_bits(key, (n + 1) // 2)
    index = jnp.concatenate([bits >> 16, bits & 0xFFFF])[:n]
    return jnp.asarray(_gaussian_quantiles())[index].reshape(shape)


def _noisy(key: Array, image: Array, visible: Array, sigma: float) -> Array:
    if sigma == 0:
        return image
    noise = gaussian(key, image.shape) * jnp.float32(sigma)
    return image + noise * visible[..., None]


def _augment(key: Array, views: Views, i: int, e: int, positive: bool, recipe: PairRecipe):
    """Augmented (normals_i, normals_e, vdnoc_e, target or None, visible mask of i)."""
    a, b = decode_view(views, i, recipe), decode_view(views, e, recipe)
    t = target(views, a, e) if positive else None
    keys = jax.random.split(key, 5)
    ni, ne, ve = a["normals"], b["normals"], b["vdnoc"]
    mask_i, mask_e = a["mask"], b["mask"]
    if recipe.occlusion_max > 0:
        hidden_i, _ = occluder(keys[0], mask_i, recipe.occlusion_max)
        hidden_e, _ = occluder(keys[1], mask_e, recipe.occlusion_max)
        ni = jnp.where(hidden_i[..., None], 0.0, ni)
        if t is not None:
            t = jnp.where(hidden_i[..., None], 0.0, t)
        ne = jnp.where(hidden_e[..., None], 0.0, ne)
        ve = jnp.where(hidden_e[..., None], 0.0, ve)
        mask_i, mask_e = mask_i & ~hidden_i, mask_e & ~hidden_e
    sigma = recipe.noise_sigma
    return (
        _noisy(keys[2], ni, mask_i, sigma),
        _noisy(keys[3], ne, mask_e, sigma),
        _noisy(keys[4], ve, mask_e, sigma),
        t,
        mask_i,
    )


def positive_views(key: Array, views: Views) -> tuple[Array, Array]:
    """(anchor, partner) share view indices of one positive pair."""
    k_object, k_anchor, k_partner = jax.random.split(key, 3)
    o = views["anchor_objects"][_pick(k_object, views["num_anchor_objects"])]
    a = views["anchors"][views["anchor_start"][o] + _pick(k_anchor, views["anchor_count"][o])]
    start = views["partner_offsets"][a]
    degree = views["partner_offsets"][a + 1] - start  # partners and the anchor itself
    r = _pick(k_partner, degree - 1)
    r = r + (r >= views["self_position"][a])  # step over the anchor itself
    return a, views["object_start"][o] + views["partners"][start + r]


def missing_number(views: Views, a: Array, r: Array, steps: int) -> Array:
    """The ``r``-th (from 0) local view number absent from view ``a``'s sorted partner list.

    With L the list, ``L[j] - j`` counts the numbers missing below ``L[j]`` and never decreases,
    so the answer is ``r + #{j : L[j] - j <= r}``, found by binary search.
    """
    start = views["partner_offsets"][a]
    degree = views["partner_offsets"][a + 1] - start
    lo, hi = jnp.int32(0), degree  # the first j with L[j] - j > r lies in [lo, hi]

    def halve(_, bounds):
        lo, hi = bounds
        mid = (lo + hi) // 2
        below = views["partners"][start + jnp.minimum(mid, degree - 1)] - mid <= r
        go_right = (mid < hi) & below
        return jnp.where(go_right, mid + 1, lo), jnp.where(go_right, hi, mid)

    lo, _ = jax.lax.fori_loop(0, steps, halve, (lo, hi))
    return r + lo


def negative_views(key: Array, views: Views, steps: int) -> tuple[Array, Array]:
    """(view, other) share view indices of one negative pair."""
    k_object, k_view, k_same, k_rank, k_other, k_other_view = jax.random.split(key, 6)
    n = views["num_objects"]
    o = _pick(k_object, n)
    a = views["object_start"][o] + _pick(k_view, views["object_count"][o])
    degree = views["partner_offsets"][a + 1] - views["partner_offsets"][a]
    strangers = views["object_count"][o] - degree  # same-object views that are not partners
    same = (jax.random.uniform(k_same) < 0.5) & (strangers > 0)
    local = missing_number(views, a, _pick(k_rank, strangers), steps)
    other = (o + 1 + _pick(k_other, n - 1)) % n
    b_other = views["object_start"][other] + _pick(k_other_view, views["object_count"][other])
    return a, jnp.where(same, views["object_start"][o] + local, b_other)


def build_rows(
    views: Views,
    seed: int | Array,
    step: int | Array,
    positive_rows: Array,
    negative_rows: Array,
    recipe: PairRecipe,
) -> dict[str, Array]:
    """The rows ``positive_rows`` and ``negative_rows`` of batch ``step`` (the train step's
    fields, see :class:`dgcmjax.training.batches.PairBatch`), and the share view indices
    (i, e) of each row: ``positive_sources`` (P, 2), ``negative_sources`` (N, 2)."""

    def positive(row):
        key = row_key(seed, step, 0, row)
        k_pick, k_images = jax.random.split(key)
        i, e = positive_views(k_pick, views)
        return (*_augment(k_images, views, i, e, True, recipe), jnp.stack([i, e]))

    def negative(row):
        key = row_key(seed, step, 1, row)
        k_pick, k_images = jax.random.split(key)
        i, e = negative_views(k_pick, views, recipe.search_steps)
        ni, ne, _, _, _ = _augment(k_images, views, i, e, False, recipe)
        return ni, ne, jnp.stack([i, e])

    ni, ne, ve, t, mask, pos_sources = jax.vmap(positive)(positive_rows)
    neg_i, neg_e, neg_sources = jax.vmap(negative)(negative_rows)
    return {
        "normals_i": ni,
        "normals_e": ne,
        "vdnoc_e": ve,
        "target": t,
        "mask_i": mask,
        "negative_i": neg_i,
        "negative_e": neg_e,
        "positive_sources": pos_sources,
        "negative_sources": neg_sources,
    }
