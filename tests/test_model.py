"""Network shapes for the paper's and a small configuration."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from dgcmjax.network import conv, pooling
from dgcmjax.network.conv import Conv, SubpixelConvTranspose
from dgcmjax.network.flax_model import DGCMNet, ModelConfig
from dgcmjax.network.padding import max_pool_3x3_s2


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


U = 2.0**-24  # float32's unit roundoff


def _values_and_grads(layer, x, absolute: bool = False):
    """The layer's output and the gradients of a random projection of it w.r.t. x and kernel.

    ``absolute``: the same with |parameters|, |x| and |projection|: each output and gradient is
    then the sum of the absolute values of the products the real one sums (the layer is linear
    in each), the scale of its float32 rounding (:func:`_assert_within_rounding`).
    """
    graphdef, params = nnx.split(layer)
    probe = jax.random.normal(jax.random.key(7), jax.eval_shape(layer, x).shape)
    if absolute:
        params, x, probe = jax.tree.map(jnp.abs, params), jnp.abs(x), jnp.abs(probe)
    apply = jax.jit(lambda params, x: nnx.merge(graphdef, params)(x))
    y = apply(params, x)
    grad = jax.jit(jax.grad(lambda params, x: jnp.sum(apply(params, x) * probe), argnums=(0, 1)))
    return y, grad(params, x)


def _assert_within_rounding(ours, flax, x, terms: int) -> None:
    """Our layer's values and gradients equal Flax's to float32 rounding, whatever the CPU.

    A float32 sum of n products, in any order, lies within gamma_n * sum |a_i b_i| of the exact
    sum, gamma_n = n u / (1 - n u) (Higham, Accuracy and Stability of Numerical Algorithms, 3.1),
    so two formulations differ by at most twice that; ``terms`` bounds n for every output and
    gradient, and the sums of absolute products come from :func:`_values_and_grads`.
    An absolute threshold (1e-5 before) holds only for the sizes and values it was tried on.
    """
    gamma = terms * U / (1 - terms * U)
    y_ours, g_ours = _values_and_grads(ours, x)
    y_flax, g_flax = _values_and_grads(flax, x)
    y_abs, g_abs = _values_and_grads(flax, x, absolute=True)
    assert y_ours.shape == y_flax.shape
    pairs = [(y_ours, y_flax, y_abs)]
    leaves = [jax.tree.leaves(g) for g in (g_ours, g_flax, g_abs)]
    pairs += list(zip(*leaves, strict=True))
    for a, b, scale in pairs:
        assert bool(jnp.all(jnp.abs(a - b) <= 2 * gamma * scale + 1e-30)), float(
            jnp.max(jnp.abs(a - b) - 2 * gamma * scale)
        )


@pytest.mark.parametrize(
    ("kernel", "stride", "size"),
    [
        (5, 2, (4, 4)),
        (5, 2, (2, 3)),
        (4, 2, (3, 5)),
        (3, 2, (1, 1)),
        (5, 3, (3, 2)),
        (2, 2, (3, 3)),
    ],
)
def test_subpixel_transpose_conv_equals_flax(kernel, stride, size):
    """The dense sub-pixel form is nnx.ConvTranspose (lax.conv_transpose, SAME): values and
    gradients, including inputs smaller than the sub-kernel (the matmul path)."""
    ours = SubpixelConvTranspose(6, 5, kernel, stride, rngs=nnx.Rngs(0))
    flax = nnx.ConvTranspose(6, 5, (kernel, kernel), strides=stride, rngs=nnx.Rngs(0))
    bias = jax.random.normal(jax.random.key(1), (5,))
    ours.bias[...] = bias
    flax.bias[...] = bias
    x = jax.random.normal(jax.random.key(2), (2, *size, 6))
    assert ours(x).shape == (2, stride * size[0], stride * size[1], 5)
    # Sums: an output over k*k*6 taps (+ bias), x's gradient over k*k*5, the kernel's and
    # bias's over the 2 * H * W outputs.
    outputs = 2 * stride * size[0] * stride * size[1]
    _assert_within_rounding(ours, flax, x, max(kernel * kernel * 6 + 1, outputs))


@pytest.mark.parametrize(("stride", "size"), [(1, 6), (2, 6), (2, 7)])
def test_pointwise_conv_equals_flax(stride, size):
    ours = Conv(6, 5, (1, 1), strides=stride, rngs=nnx.Rngs(0))
    flax = nnx.Conv(6, 5, (1, 1), strides=stride, rngs=nnx.Rngs(0))
    ours.bias[...] = flax.bias[...] = jax.random.normal(jax.random.key(1), (5,))
    x = jax.random.normal(jax.random.key(2), (2, size, size, 6))
    # Sums: an output over 6 channels (+ bias), the kernel's gradient over the 2 * H * W outputs.
    _assert_within_rounding(ours, flax, x, 2 * size * size + 1)


@pytest.mark.parametrize("size", [(8, 8), (7, 5)])
@pytest.mark.parametrize("ties", [False, True])
def test_max_pool_equals_flax_in_jax_and_numpy(size, ties):
    x = jax.random.normal(jax.random.key(3), (2, *size, 4))
    if ties:  # few distinct values: most windows hold their maximum more than once
        x = jnp.round(2 * x) / 2
    flax = lambda x: nnx.max_pool(x, (3, 3), strides=(2, 2), padding="SAME")  # noqa: E731
    assert jnp.array_equal(pooling.max_pool_3x3_s2(x), flax(x))
    assert jnp.array_equal(max_pool_3x3_s2(x, jnp), flax(x))
    assert np.array_equal(max_pool_3x3_s2(np.asarray(x), np), np.asarray(flax(x)))
    probe = jax.random.normal(jax.random.key(4), flax(x).shape)
    grads = [
        jax.jit(jax.grad(lambda x, f=f: jnp.sum(f(x) * probe)))(x)
        for f in (pooling.max_pool_3x3_s2, flax)
    ]
    # Each output's cotangent goes to one input, the first maximal one in the window (as XLA's
    # select_and_scatter), ties included; an input shared by windows (at most 4) sums theirs in
    # another order: equal to gamma_4 * sum |cotangents| each (float32 rounding, Higham 3.1),
    # the sum of |cotangents| being the gradient of the |probe| projection.
    scale = jax.grad(lambda x: jnp.sum(flax(x) * jnp.abs(probe)))(x)
    gamma = 4 * U / (1 - 4 * U)
    assert bool(jnp.all(jnp.abs(grads[0] - grads[1]) <= 2 * gamma * scale))


@pytest.mark.parametrize(
    ("kernel", "stride", "size"), [(3, 2, (4, 4)), (3, 2, (7, 5)), (2, 2, (2, 2)), (5, 1, (3, 4))]
)
def test_small_output_conv_equals_flax(kernel, stride, size):
    """Outputs of at most PATCH_MATMUL_MAX_PIXELS pixels go through one matrix product of the
    patches (SAME padding, odd and even sizes): values and gradients as nnx.Conv."""
    assert -(-size[0] // stride) * -(-size[1] // stride) <= conv.PATCH_MATMUL_MAX_PIXELS
    ours = Conv(6, 5, (kernel, kernel), strides=stride, rngs=nnx.Rngs(0))
    flax = nnx.Conv(6, 5, (kernel, kernel), strides=stride, rngs=nnx.Rngs(0))
    ours.bias[...] = flax.bias[...] = jax.random.normal(jax.random.key(1), (5,))
    x = jax.random.normal(jax.random.key(2), (2, *size, 6))
    # Sums: an output over k*k*6 taps (+ bias), x's gradient over k*k*5, the kernel's over the
    # (at most 2 * H * W) outputs.
    _assert_within_rounding(ours, flax, x, max(kernel * kernel * 6 + 1, 2 * size[0] * size[1]))
