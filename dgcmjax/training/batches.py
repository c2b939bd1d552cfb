"""Training pairs from a rendered dataset: sampling, the VD-NOC target, online augmentation.

Batch ``k`` is a pure function of (dataset, objects, seed, k): nothing but the step number needs
restoring to resume mid-epoch. A batch holds ``positives`` positive pairs and ``negatives``
negative pairs in separate arrays (the decoder runs on the positives only). Every pair draws
from its own random stream, keyed by (seed, k, positive or negative, row), so any subset of a
batch's rows (a process's share of it on a cluster) is built alone and equals those rows of the
whole batch.

- Positive: two views of the same object sharing more than half of their visible surface
  (render.pairs.is_positive_pair), found by rejection sampling among that object's views.
- Negative: half of them another object's view, half a view of the same object sharing at most
  half (falling back to another object when none is found quickly).
- Target V_{i;e}: render.pairs.pair_target (canonical coordinates of i through e's pose, scale
  and VD-NOC normalisation).
- Augmentation (paper Table 1), independently per image: an occluder covering a fraction
  U(0, 0.25) of the object's pixels (a half-plane cut from a random direction) zeroes the
  normals and the VD-NOC there (for i: its normals and the target); Gaussian noise sigma 0.01 on
  the network's inputs (normals, VD-NOC) on object pixels.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from render.dataset import Dataset, open_dataset
from render.pairs import is_positive_pair, pair_target


@dataclasses.dataclass(frozen=True)
class AugmentConfig:
    occlusion_max: float = 0.25  # occluded fraction U(0, occlusion_max) of the object's pixels
    noise_sigma: float = 0.01  # Gaussian noise on normals and VD-NOC inputs


@dataclasses.dataclass
class PairBatch:
    """Arrays of one batch: P positive pairs (i, e) and N negative pairs, S = crop size.

    Positives and negatives are kept apart so that each can be split evenly over devices and
    every device decodes just its positives.
    """

    normals_i: np.ndarray  # (P, S, S, 3) float32
    normals_e: np.ndarray  # (P, S, S, 3) float32
    vdnoc_e: np.ndarray  # (P, S, S, 3) float32
    target: np.ndarray  # (P, S, S, 3) float32: V_{i;e}, 0 off i's (visible) object pixels
    mask_i: np.ndarray  # (P, S, S) bool: i's visible object pixels
    negative_i: np.ndarray  # (N, S, S, 3) float32 normals
    negative_e: np.ndarray  # (N, S, S, 3) float32 normals
    sources: np.ndarray  # (P + N, 2) int64 dataset indices of (i, e); host-side only

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays the training step takes."""
        return {k: v for k, v in dataclasses.asdict(self).items() if k != "sources"}

    @staticmethod
    def layout(positives: int, negatives: int, size: int) -> list[tuple[str, tuple, np.dtype]]:
        """(field, shape, dtype) of every array of a batch of P positives, N negatives, S px."""
        P, N, S = positives, negatives, size
        image, f32 = (S, S, 3), np.dtype(np.float32)
        return [
            ("normals_i", (P, *image), f32),
            ("normals_e", (P, *image), f32),
            ("vdnoc_e", (P, *image), f32),
            ("target", (P, *image), f32),
            ("mask_i", (P, S, S), np.dtype(bool)),
            ("negative_i", (N, *image), f32),
            ("negative_e", (N, *image), f32),
            ("sources", (P + N, 2), np.dtype(np.int64)),
        ]


def occlusion_mask(mask: np.ndarray, rng: np.random.Generator, max_fraction: float) -> np.ndarray:
    """(S, S) bool pixels of ``mask`` hidden by a straight-edged occluder.

    The occluder is a half-plane from a random direction whose edge is placed so that it covers a
    fraction U(0, max_fraction) of the object's pixels.
    """
    fraction = rng.uniform(0.0, max_fraction)
    rows, cols = np.nonzero(mask)
    hidden = np.zeros_like(mask)
    count = round(fraction * len(rows))
    if count == 0:
        return hidden
    angle = rng.uniform(0, 2 * np.pi)
    along = cols * np.cos(angle) + rows * np.sin(angle)
    order = np.argsort(-along, kind="stable")[:count]
    hidden[rows[order], cols[order]] = True
    return hidden


@dataclasses.dataclass(frozen=True)
class SamplerSpec:
    """What another process needs to build the same :class:`PairSampler` (picklable)."""

    root: str
    objects: tuple[int, ...]
    positives: int
    negatives: int
    seed: int
    augment: AugmentConfig | None
    max_tries: int

    def build(self) -> PairSampler:
        return PairSampler(
            open_dataset(self.root),
            self.objects,
            self.positives,
            self.negatives,
            self.seed,
            self.augment,
            self.max_tries,
        )


class PairSampler:
    """Deterministic pair batches over the views of ``objects`` in ``dataset``."""

    def __init__(
        self,
        dataset: Dataset,
        objects: Sequence[int],
        positives: int,
        negatives: int,
        seed: int,
        augment: AugmentConfig | None = AugmentConfig(),
        max_tries: int = 32,
    ) -> None:
        self.ds = dataset
        self.positives, self.negatives = positives, negatives
        self.seed = seed
        self.augment = augment
        self.max_tries = max_tries
        object_index = np.concatenate([s.meta["object_index"] for s in self._opened_shards()])
        self.objects = sorted(int(k) for k in objects)
        self.views = {k: np.flatnonzero(object_index == k) for k in self.objects}
        empty = [k for k, v in self.views.items() if len(v) < 2]
        if empty:
            raise ValueError(f"objects {empty} have fewer than two views in {dataset.root}")

    def spec(self) -> SamplerSpec:
        """This sampler as a picklable recipe (worker processes open the dataset themselves)."""
        return SamplerSpec(
            str(self.ds.root),
            tuple(self.objects),
            self.positives,
            self.negatives,
            self.seed,
            self.augment,
            self.max_tries,
        )

    def _opened_shards(self):
        for shard in self.ds.shards:
            len(shard)  # opens it and loads its meta
            yield shard

    def _view(self, rng: np.random.Generator, k: int) -> int:
        return int(rng.choice(self.views[k]))

    def _positive(self, rng: np.random.Generator) -> tuple[dict, dict]:
        """Candidates are tested on their visibility alone; only the chosen one is decoded."""
        while True:
            k = self.objects[int(rng.integers(len(self.objects)))]
            a = self.ds[self._view(rng, k)]
            for _ in range(self.max_tries):
                j = self._view(rng, k)
                if j == a["sample_index"]:
                    continue
                if is_positive_pair(a, self.ds.visibility(j)):
                    return a, self.ds[j]

    def _negative(self, rng: np.random.Generator) -> tuple[dict, dict]:
        k = self.objects[int(rng.integers(len(self.objects)))]
        a = self.ds[self._view(rng, k)]
        if rng.uniform() < 0.5:  # the same object from a view sharing too little
            for _ in range(self.max_tries // 4):
                j = self._view(rng, k)
                if not is_positive_pair(a, self.ds.visibility(j)):
                    return a, self.ds[j]
        others = [o for o in self.objects if o != k] or [k]
        b = self.ds[self._view(rng, others[int(rng.integers(len(others)))])]
        if is_positive_pair(a, b):  # only one object and no negative view found
            raise ValueError("cannot form a negative pair: train on at least two objects")
        return a, b

    def _noise(self, rng: np.random.Generator, image: np.ndarray, mask: np.ndarray) -> np.ndarray:
        if self.augment is None or self.augment.noise_sigma == 0:
            return image
        noisy = image.copy()  # noise on object pixels only: draw just those
        noise = rng.standard_normal((int(mask.sum()), image.shape[-1]), dtype=np.float32)
        noisy[mask] += np.float32(self.augment.noise_sigma) * noise
        return noisy

    def _pair_images(self, rng: np.random.Generator, i: dict, e: dict, positive: bool):
        """Augmented (normals_i, normals_e, vdnoc_e, target, visible mask of i)."""
        target = pair_target(i, e) if positive else None
        ni, mask_i = i["normals"], i["mask"]
        ne, ve, mask_e = e["normals"], e["vdnoc"], e["mask"]
        if self.augment is not None:
            hidden = occlusion_mask(mask_i, rng, self.augment.occlusion_max)
            ni = np.where(hidden[..., None], 0.0, ni)
            if target is not None:
                target = np.where(hidden[..., None], 0.0, target)
            mask_i = mask_i & ~hidden
            hidden = occlusion_mask(mask_e, rng, self.augment.occlusion_max)
            ne = np.where(hidden[..., None], 0.0, ne)
            ve = np.where(hidden[..., None], 0.0, ve)
            mask_e = mask_e & ~hidden
        return (
            self._noise(rng, ni, mask_i),
            self._noise(rng, ne, mask_e),
            self._noise(rng, ve, mask_e),
            target,
            mask_i,
        )

    def _rng(self, step: int, kind: int, row: int) -> np.random.Generator:
        """The random stream of one pair: kind 0 for positives, 1 for negatives."""
        return np.random.default_rng([self.seed, step, kind, row])

    def batch(
        self, step: int, positive_rows: range | None = None, negative_rows: range | None = None
    ) -> PairBatch:
        """Batch ``step``, or only its rows ``positive_rows`` and ``negative_rows`` (default all)."""
        positive_rows = range(self.positives) if positive_rows is None else positive_rows
        negative_rows = range(self.negatives) if negative_rows is None else negative_rows
        for rows, count, kind in (
            (positive_rows, self.positives, "positive"),
            (negative_rows, self.negatives, "negative"),
        ):
            if rows.step != 1 or not 0 <= rows.start <= rows.stop <= count:
                raise ValueError(f"{kind} rows {rows} are not a slice of range({count})")
        pos, neg, sources = [], [], []
        for kind, rows, draw, out in (
            (0, positive_rows, self._positive, pos),
            (1, negative_rows, self._negative, neg),
        ):
            for row in rows:
                rng = self._rng(step, kind, row)
                i, e = draw(rng)
                out.append(self._pair_images(rng, i, e, kind == 0))
                sources.append((i["sample_index"], e["sample_index"]))
        S = self.ds.size

        def stack(items, k, shape=(S, S, 3), dtype=np.float32):
            if not items:
                return np.zeros((0, *shape), dtype)
            return np.stack([x[k] for x in items]).astype(dtype)

        return PairBatch(
            normals_i=stack(pos, 0),
            normals_e=stack(pos, 1),
            vdnoc_e=stack(pos, 2),
            target=stack(pos, 3),
            mask_i=stack(pos, 4, (S, S), bool),
            negative_i=stack(neg, 0),
            negative_e=stack(neg, 1),
            sources=np.array(sources, dtype=np.int64).reshape(-1, 2),
        )
