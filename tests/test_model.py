"""Network shapes for the paper's and a small configuration."""

import jax
import jax.numpy as jnp
import pytest
from flax import nnx

from dgcmjax.model import DGCMNet, ModelConfig


@pytest.mark.parametrize(("size", "width"), [(64, 0.125), (128, 0.125)])
def test_shapes_follow_the_paper(size, width):
    cfg = ModelConfig(crop_size=size, width=width)
    model = DGCMNet(cfg, rngs=nnx.Rngs(0))
    x = jax.random.normal(jax.random.key(0), (3, size, size, 3))

    @nnx.jit
    def forward(model, x):
        return model(x, x, x, decode=2), model.geometry(x)[1]

    (f_i, f_e, v), skips = forward(model, x)
    assert f_i.shape == f_e.shape == (3, 256)
    assert v.shape == (2, size, size, 3)
    assert float(jnp.abs(f_i).max()) <= 1.0 and float(jnp.abs(v).max()) <= 1.0  # tanh
    assert [s.shape[1] for s in skips] == [size // 2, size // 4, size // 8, size // 16, size // 32]
    assert skips[2].shape[-1] == cfg.channels(512)  # conv3_x: S/8 x S/8 x 512w


def test_paper_network_size():
    model = nnx.eval_shape(lambda: DGCMNet(ModelConfig(), rngs=nnx.Rngs(0)))
    n = sum(x.size for x in jax.tree.leaves(nnx.state(model, nnx.Param)))
    assert 10e6 < n < 20e6  # ResNet-50 to conv3_x (1.4 M) + heads, VD-NOC encoder and decoder


def test_crop_size_must_divide_by_32():
    with pytest.raises(ValueError, match="multiple of 32"):
        ModelConfig(crop_size=100)
