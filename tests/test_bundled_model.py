"""The bundled model (``dgcmjax/models/small.npz``) still performs as docs/results.md states, on
held-out views rendered here, and the same measurement tells a broken model from it."""

from pathlib import Path

import numpy as np
import pytest
from conftest import BUNDLED_MODEL, REPO
from scipy.stats import beta, binom

from configs.loader import load_config
from dgcmjax.network.loading import load_model
from dgcmjax.training.batches import PairSampler
from dgcmjax.training.train_step import retrieval_accuracy
from render.dataset import Dataset, open_dataset
from render.generate import generate
from render.objects import make_procedural

SMALL_DATA = REPO / "configs" / "data" / "small.py"
# The bundled model's data: all 11 classes, instances 0-5; training held out instance 5.
CLASSES = "can,mug,cup,bottle,bowl,box,clamp,pitcher,fruit,tape,jar"
HELD_OUT_INSTANCE = 5
# docs/results.md, "The bundled model", step 8,000: retrieval 0.957 over 256 held-out views
# (245 of 256), VD-NOC error 0.081 over 4 batches of 25 positive pairs.
RETRIEVAL, RETRIEVAL_VIEWS = 245, 256
VDNOC_ERROR, VDNOC_PAIRS = 0.081, 100
ALPHA = 5e-4  # each bound's chance of failing a model as good as the documented one


def retrieval_floor(alpha: float = ALPHA) -> int:
    """Fewest correct of ``RETRIEVAL_VIEWS`` retrievals a model as good as the documented one
    gets with probability above ``1 - 2 alpha``: the documented 245 of 256 puts its accuracy
    p above the Clopper-Pearson bound at ``alpha`` (0.899), and at that p, fewer than this
    floor (213, 0.832) has binomial probability under ``alpha``."""
    p = beta.ppf(alpha, RETRIEVAL, RETRIEVAL_VIEWS - RETRIEVAL + 1)
    ks = range(RETRIEVAL_VIEWS + 1)
    return max(k for k in ks if binom.cdf(k - 1, RETRIEVAL_VIEWS, p) < alpha)


@pytest.fixture(scope="module")
def held_out(tmp_path_factory) -> Dataset:
    """Instance 5 of every class (the instances training held out) rendered by the generator
    with the bundled model's data config (configs/data/small.py: 64 px, 60 poses x 5 scales,
    3,300 views): the documented evaluation's pool, with poses drawn afresh (the generator
    seeds a pose by the object's index, here 0-10). An objects spec names instances 0..n-1,
    so the generator is handed the held-out instances as the dataset's objects."""
    objects = [make_procedural(c, HELD_OUT_INSTANCE, seed=0) for c in CLASSES.split(",")]
    config = load_config(
        SMALL_DATA, [f"--config.objects={CLASSES}", "--config.instances_per_class=1"]
    )
    out = tmp_path_factory.mktemp("held-out") / "data"
    generate(config, out, workers=2, show_progress=False, prebuilt_objects=objects)
    return open_dataset(out)


def heldout_metrics(model, ds: Dataset, seed: int = 0) -> tuple[int, float, float]:
    """(correct retrievals of 256, VD-NOC error, its standard error) of ``model`` on ``ds``, as
    training's held-out evaluation measures them (dgcmjax.training.loop.evaluate): 100 positive
    pairs without augmentation, V_{i;e} predicted from i's normals and e's normals and VD-NOC,
    mean |V - V_gt| over i's object pixels; and 256 views whose nearest other view by
    descriptor must form a positive pair. The standard error is the ratio estimator's
    (pixel-weighted mean over pairs)."""
    sampler = PairSampler(ds, range(len(ds.object_ids)), VDNOC_PAIRS, 0, seed + 1, augment=None)
    batch = sampler.batch(0)
    f_i, geometry_skips = model.encode_geometry(batch.normals_i)
    c_e, vdnoc_skips = model.encode_vdnoc(batch.vdnoc_e)
    v = model.decode(f_i, model.encode(batch.normals_e), c_e, geometry_skips, vdnoc_skips)
    mask = batch.mask_i
    per_pair = (np.abs(v - batch.target).mean(-1) * mask).sum((1, 2))
    pixels = mask.sum((1, 2))
    error = per_pair.sum() / pixels.sum()
    standard_error = np.sqrt(((per_pair - error * pixels) ** 2).sum()) / pixels.sum()
    rng = np.random.default_rng(seed + 2)
    picks = rng.choice(len(ds), size=RETRIEVAL_VIEWS, replace=False)
    views = [ds[int(i)] for i in sorted(picks)]
    descriptors = model.encode(np.stack([view["normals"] for view in views]))
    correct = round(retrieval_accuracy(descriptors, views) * RETRIEVAL_VIEWS)
    return correct, float(error), float(standard_error)


def vdnoc_ceiling(standard_error: float) -> float:
    """The documented error plus 4.2 standard errors of the difference of two means over as
    many pairs (this test's and the documented run's, taken alike: sqrt(2) x this one's);
    4.2 sigma is one-sided under ``ALPHA``. The float16 kernels move V by under 4e-4."""
    return VDNOC_ERROR + 4.2 * np.sqrt(2.0) * standard_error


def shuffled_kernels(path: Path) -> Path:
    """The bundled model with every kernel's values permuted (the same values, no structure):
    a network that loads and runs as the bundled one does, trained in nothing."""
    rng = np.random.default_rng(0)
    with np.load(BUNDLED_MODEL) as z:
        arrays = {name: z[name] for name in z.files}
    for name, value in arrays.items():
        if name.endswith("/kernel"):
            arrays[name] = rng.permutation(value.ravel()).reshape(value.shape)
    np.savez(path, **arrays)
    return path


def test_the_bundled_model_meets_its_documented_held_out_figures(held_out):
    correct, error, standard_error = heldout_metrics(load_model(BUNDLED_MODEL), held_out)
    assert correct >= retrieval_floor(), (correct, RETRIEVAL_VIEWS)
    assert error <= vdnoc_ceiling(standard_error), (error, standard_error)


def test_the_floors_fail_a_model_with_shuffled_kernels(held_out, tmp_path):
    model = load_model(shuffled_kernels(tmp_path / "shuffled.npz"))
    correct, error, standard_error = heldout_metrics(model, held_out)
    assert correct < retrieval_floor(), correct
    assert error > vdnoc_ceiling(standard_error), (error, standard_error)
