"""The numpy decoder's channels-first layers against ``jax.lax`` (an independent implementation)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dgcmjax.network.numpy_decoder import ConvCF, ConvTransposeCF

jax.config.update("jax_default_matmul_precision", "highest")


def _to_cf(x: np.ndarray) -> np.ndarray:
    return x.transpose(3, 0, 1, 2)


def _from_cf(x: np.ndarray) -> np.ndarray:
    return x.transpose(1, 2, 3, 0)


def _assert_close(got: np.ndarray, want: np.ndarray) -> None:
    """float32 sums in another order: within 1e-5 of the largest magnitude."""
    assert got.shape == want.shape and got.dtype == np.float32
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-5 * float(np.abs(want).max()))


@pytest.mark.parametrize("kernel,stride", [(5, 2), (3, 2), (4, 2), (2, 2), (1, 2), (3, 3)])
@pytest.mark.parametrize("size", [(1, 1), (2, 3), (5, 4), (9, 8)])
@pytest.mark.parametrize("channels", [(7, 5), (40, 3)])  # pads the input; pads the product
def test_transposed_convolution_is_lax_conv_transpose(kernel, stride, size, channels):
    rng = np.random.default_rng(kernel * 100 + stride * 10 + size[0])
    cin, cout = channels
    w = rng.normal(size=(kernel, kernel, cin, cout)).astype(np.float32)
    b = rng.normal(size=cout).astype(np.float32)
    x = rng.normal(size=(3, *size, cin)).astype(np.float32)
    want = jax.lax.conv_transpose(
        jnp.asarray(x),
        jnp.asarray(w),
        (stride, stride),
        "SAME",
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
    )
    _assert_close(_from_cf(ConvTransposeCF(w, b, stride)(_to_cf(x))), np.asarray(want) + b)
    _assert_close(_from_cf(ConvTransposeCF(w, None, stride)(_to_cf(x))), np.asarray(want))


@pytest.mark.parametrize("kernel", [1, 3, 5])
@pytest.mark.parametrize("channels", [(5, 7), (16, 3)])  # im2col, then products first
@pytest.mark.parametrize("size", [(1, 1), (2, 3), (6, 5)])
def test_convolution_is_lax_conv(kernel, channels, size):
    rng = np.random.default_rng(kernel * 10 + size[0])
    cin, cout = channels
    w = rng.normal(size=(kernel, kernel, cin, cout)).astype(np.float32)
    b = rng.normal(size=cout).astype(np.float32)
    x = rng.normal(size=(2, *size, cin)).astype(np.float32)
    want = jax.lax.conv_general_dilated(
        jnp.asarray(x), jnp.asarray(w), (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC")
    )
    _assert_close(_from_cf(ConvCF(w, b)(_to_cf(x))), np.asarray(want) + b)


def test_parts_are_concatenated_on_channels_and_batch_one_parts_broadcast():
    rng = np.random.default_rng(0)
    w = rng.normal(size=(5, 5, 6, 4)).astype(np.float32)
    a = rng.normal(size=(2, 3, 3, 4)).astype(np.float32)
    one = rng.normal(size=(1, 3, 3, 2)).astype(np.float32)
    joined = np.concatenate([a, np.broadcast_to(one, (2, 3, 3, 2))], axis=-1)
    layer = ConvTransposeCF(w, None, 2)
    _assert_close(layer([_to_cf(a), _to_cf(one)]), layer(_to_cf(joined)))
    conv = ConvCF(w[:3, :3], np.zeros(4, np.float32))
    _assert_close(conv([_to_cf(a), _to_cf(one)]), conv(_to_cf(joined)))
