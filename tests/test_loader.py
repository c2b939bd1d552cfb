"""Pair batches: any subset of a batch's rows alone equals those rows of the whole batch, and
worker processes make the same batches, in step order, as the background thread."""

import dataclasses
import os

import numpy as np
import pytest

from dgcmjax.training import loader
from dgcmjax.training.batches import PairBatch, PairSampler
from dgcmjax.training.loader import batches
from render.dataset import open_dataset


@pytest.fixture(scope="module")
def sampler(tiny_dataset) -> PairSampler:
    ds = open_dataset(tiny_dataset)
    return PairSampler(ds, range(len(ds.object_ids)), 4, 3, seed=5)


def assert_same(a: PairBatch, b: PairBatch) -> None:
    for field in dataclasses.fields(PairBatch):
        np.testing.assert_array_equal(getattr(a, field.name), getattr(b, field.name), field.name)


def test_a_share_of_the_rows_equals_those_rows_of_the_whole_batch(sampler):
    whole = sampler.batch(7)
    part = sampler.batch(7, range(1, 3), range(2, 3))
    assert part.normals_i.shape[0] == 2 and part.negative_i.shape[0] == 1
    np.testing.assert_array_equal(part.normals_i, whole.normals_i[1:3])
    np.testing.assert_array_equal(part.target, whole.target[1:3])
    np.testing.assert_array_equal(part.mask_i, whole.mask_i[1:3])
    np.testing.assert_array_equal(part.negative_e, whole.negative_e[2:3])
    np.testing.assert_array_equal(part.sources, whole.sources[[1, 2, 4 + 2]])
    assert not np.array_equal(whole.normals_i, sampler.batch(8).normals_i)


def test_rows_outside_the_batch_are_refused(sampler):
    with pytest.raises(ValueError, match="positive rows"):
        sampler.batch(0, range(3, 6))
    with pytest.raises(ValueError, match="negative rows"):
        sampler.batch(0, None, range(0, 4, 2))


@pytest.mark.parametrize("handover", ["shared memory", "pickled"])
def test_worker_processes_make_the_threads_batches_in_step_order(sampler, handover, monkeypatch):
    """Both hand-overs: blocks in /dev/shm, and pickled results where /dev/shm is too small."""
    if handover == "pickled":
        monkeypatch.setattr(loader, "_shared_blocks", lambda count, nbytes: None)

    def first(n, **kw):
        out = []
        for step, batch in batches(sampler, 3, **kw):
            out.append((step, batch))
            if len(out) == n:
                return out

    threaded = first(4, workers=0)
    shared_before = set(os.listdir("/dev/shm"))
    pooled = first(4, workers=2, positive_rows=None, negative_rows=None)
    assert set(os.listdir("/dev/shm")) <= shared_before, "the loader left blocks in /dev/shm"
    assert [s for s, _ in threaded] == [s for s, _ in pooled] == [3, 4, 5, 6]
    for (_, a), (_, b) in zip(threaded, pooled, strict=True):
        assert_same(a, b)
    with pytest.raises(ValueError, match="loader workers"):
        next(batches(sampler, 0, workers=-1))
