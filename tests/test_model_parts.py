"""A model file cut into bounded parts and joined again is the same model."""

import numpy as np
import pytest
from conftest import BUNDLED_MODEL

from dgcmjax.network import model_parts
from dgcmjax.network.loading import load_model


def test_parts_are_bounded_and_join_into_the_same_model(tmp_path):
    bound = 4 * 2**20  # the largest array (the first up-convolution's kernel) takes 3.8 MB
    parts = model_parts.split(BUNDLED_MODEL, bound, tmp_path)
    assert len(parts) > 2 and all(p.stat().st_size <= bound for p in parts)
    joined = model_parts.join(reversed(parts), tmp_path / "joined.npz")
    with np.load(BUNDLED_MODEL) as a, np.load(joined) as b:
        assert sorted(a.files) == sorted(b.files)
        for name in a.files:
            assert a[name].dtype == b[name].dtype
            np.testing.assert_array_equal(a[name], b[name])
    original, rebuilt = load_model(BUNDLED_MODEL, "numpy"), load_model(joined, "numpy")
    S = original.config.crop_size
    x = np.random.default_rng(0).standard_normal((2, S, S, 3)).astype(np.float32)
    np.testing.assert_array_equal(original.encode(x), rebuilt.encode(x))
    with pytest.raises(model_parts.PartsError, match="missing"):
        model_parts.join(parts[1:], tmp_path / "short.npz")
    with pytest.raises(model_parts.PartsError, match="twice"):
        model_parts.join([parts[0], *parts], tmp_path / "twice.npz")
    with pytest.raises(model_parts.PartsError, match="over"):
        model_parts.split(BUNDLED_MODEL, 4096, tmp_path / "tiny")
