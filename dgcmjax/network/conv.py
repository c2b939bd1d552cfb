"""Convolutions as this CPU runs them fastest, with ``nnx.Conv``'s and ``nnx.ConvTranspose``'s
parameters (names, shapes, initialisation), so checkpoints and exported models do not depend
on the formulation.

- :class:`Conv`: 1x1 kernels as matrix products (:func:`pointwise`), outputs of a few pixels as
  one matrix product of their patches (:func:`patch_conv`), XLA's convolution otherwise.
- :class:`SubpixelConvTranspose`: a strided transposed convolution as a stride-1 convolution with
  one sub-kernel per output phase (:func:`subpixel_kernel`), then depth-to-space.

Each choice was kept where alternating A/B runs of the training step measured it faster; the
tests check values and gradients against the Flax layers.

Both take Flax's ``dtype`` (the computation's; ``param_dtype`` stays float32): every path casts
its input, kernel and bias to it, as ``nnx.Conv`` does, so with ``dtype=jnp.bfloat16`` the
matrix products and convolutions run in bfloat16 and return bfloat16, while the parameters and
their gradients stay float32.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import nnx

from dgcmjax.network.padding import same_padding, subpixel_taps

Array = jax.Array


PATCH_MATMUL_MAX_PIXELS = 16
"""Convolutions with at most this many output pixels an image run as :func:`patch_conv`."""


class Conv(nnx.Conv):
    """``nnx.Conv`` (SAME, square) whose 1x1 kernels and small outputs run as matrix products.

    XLA's CPU convolution and its gradients are about 3x slower than ``dot`` for a 1x1 kernel
    (ResNet's 16 -> 64 channels at 16x16: 9.0 against 2.8 ms forward and backward). A SAME 1x1
    convolution of stride s reads input pixel ``s * o`` for output pixel o (it pads nothing).
    On maps of a few pixels XLA's convolution gradients take a slow path (one of the geometry
    head's, on its 4 x 4 maps at width 0.5 and batch 100, took 31 ms), and its weight gradients
    transpose their input to put the batch last; there :func:`patch_conv` (at most
    :data:`PATCH_MATMUL_MAX_PIXELS` output pixels) is one matrix product of a small patch array.
    Parameters and their names are those of ``nnx.Conv``.
    """

    def __call__(self, x: Array) -> Array:
        """(B, H, W, Cin) -> (B, ceil(H / s), ceil(W / s), Cout) in ``self.dtype`` (None: the
        promoted type of x and the parameters, as ``nnx.Conv``)."""
        k = self.kernel_size[0]
        s = self.strides if isinstance(self.strides, int) else self.strides[0]
        small = -(-x.shape[1] // s) * -(-x.shape[2] // s) <= PATCH_MATMUL_MAX_PIXELS
        if k != 1 and not small:
            return super().__call__(x)  # nnx.Conv casts to self.dtype itself
        bias = self.bias[...] if self.bias is not None else None
        x, kernel, bias = self.promote_dtype((x, self.kernel[...], bias), dtype=self.dtype)
        if k == 1:
            y = pointwise(x[:, ::s, ::s], kernel[0, 0])
        else:
            pads = (same_padding(x.shape[1], k, s), same_padding(x.shape[2], k, s))
            y = patch_conv(x, kernel, s, pads)
        return y + bias if bias is not None else y


@jax.custom_vjp
def pointwise(x: Array, kernel: Array) -> Array:
    """x (..., Cin) @ kernel (Cin, Cout): a 1x1 convolution.

    Its gradient is autodiff's, with the kernel's written as ``(g^T x)^T`` rather than
    ``x^T g`` (the same products and sums): XLA then lays the output gradient out so that a
    training step of the small network runs 3 % faster (alternating A/B runs, identical
    parameters after a step)."""
    return x @ kernel


def _pointwise_forward(x: Array, kernel: Array) -> tuple[Array, tuple[Array, Array]]:
    return x @ kernel, (x, kernel)


def _pointwise_backward(residuals: tuple[Array, Array], g: Array) -> tuple[Array, Array]:
    x, kernel = residuals
    cin, cout = kernel.shape
    return g @ kernel.T, (g.reshape(-1, cout).T @ x.reshape(-1, cin)).T


pointwise.defvjp(_pointwise_forward, _pointwise_backward)


def patch_conv(
    x: Array, kernel: Array, stride: int, pads: tuple[tuple[int, int], tuple[int, int]]
) -> Array:
    """Correlation of x (B, H, W, Cin) with kernel (D, D, Cin, Cout) at ``stride``, padded by
    ``pads`` ((before, after) of rows, of columns), as one matrix product of the D * D strided
    windows concatenated on channels (im2col) -> (B, Ho, Wo, Cout), ``Ho = (H + sum(pads[0]) - D)
    // stride + 1``. Cheap where the output is small; the patch array is D^2 / stride^2 the
    input's size."""
    D = kernel.shape[0]
    xp = jnp.pad(x, ((0, 0), *pads, (0, 0)))
    H = (xp.shape[1] - D) // stride + 1
    W = (xp.shape[2] - D) // stride + 1
    windows = [
        xp[:, i : i + stride * (H - 1) + 1 : stride, j : j + stride * (W - 1) + 1 : stride]
        for i in range(D)
        for j in range(D)
    ]
    return jnp.concatenate(windows, axis=-1) @ kernel.reshape(-1, kernel.shape[-1])


Taps = tuple[tuple[int, ...], ...]


def _subpixel_blocks(taps: Taps, kernel: int) -> list[list[list[tuple[int, int] | None]]]:
    """For each sub-kernel offset (dy, dx), the kernel tap (ty, tx) of each output phase
    (ry, rx) in row-major phase order, or None for a zero tap (``taps`` from
    :func:`subpixel_taps` for a ``kernel``-sized kernel, whose index ``kernel`` is the zero tap)."""
    stride, D = len(taps), len(taps[0])
    return [
        [
            [
                None if kernel in (taps[ry][dy], taps[rx][dx]) else (taps[ry][dy], taps[rx][dx])
                for ry in range(stride)
                for rx in range(stride)
            ]
            for dx in range(D)
        ]
        for dy in range(D)
    ]


@functools.partial(jax.custom_vjp, nondiff_argnums=(1,))
def subpixel_kernel(kernel: Array, taps: Taps) -> Array:
    """The stride-1 kernel (D, D, Cin, stride^2 * Cout) of a transposed convolution's kernel
    (k, k, Cin, Cout): block ``ry * stride + rx`` of its last axis at (dy, dx) is tap
    ``(taps[ry][dy], taps[rx][dx])``, zero where either is the zero tap.

    Both it and its gradient are copies of whole (Cin, Cout) blocks (every kernel tap serves
    exactly one phase and offset); written out, the gradient is one concatenation instead of
    the scatter-add into a zero-padded kernel that differentiating an index gather gives.
    """
    zeros = jnp.zeros(kernel.shape[2:], kernel.dtype)
    return jnp.stack(
        [
            jnp.stack(
                [
                    jnp.concatenate([zeros if t is None else kernel[t] for t in phases], axis=-1)
                    for phases in row
                ]
            )
            for row in _subpixel_blocks(taps, kernel.shape[0])
        ]
    )


def _subpixel_kernel_forward(kernel: Array, taps: Taps) -> tuple[Array, tuple[int, ...]]:
    return subpixel_kernel(kernel, taps), kernel.shape


def _subpixel_kernel_backward(taps: Taps, shape: tuple[int, ...], cotangent: Array) -> tuple[Array]:
    cout = shape[-1]
    source: dict[tuple[int, int], Array] = {}
    for dy, row in enumerate(_subpixel_blocks(taps, shape[0])):
        for dx, phases in enumerate(row):
            for b, t in enumerate(phases):
                if t is not None:
                    source[t] = cotangent[dy, dx, :, b * cout : (b + 1) * cout]
    zeros = jnp.zeros(shape[2:], cotangent.dtype)
    grad = [[source.get((ty, tx), zeros) for tx in range(shape[1])] for ty in range(shape[0])]
    return (jnp.stack([jnp.stack(row) for row in grad]),)


subpixel_kernel.defvjp(_subpixel_kernel_forward, _subpixel_kernel_backward)


def stride1_conv(x: Array, kernel: Array, pad: tuple[int, int]) -> Array:
    """Stride-1 correlation of x (B, H, W, Cin) with kernel (D, D, Cin, Cout), padding ``pad``
    (before, after) on both axes -> (B, H + sum(pad) - D + 1, ..., Cout).

    Inputs smaller than the kernel go through one matrix product of their shifted windows: XLA's
    CPU convolution takes a slow path there (a 2x2 input with a 3x3 kernel, 576 -> 256 channels:
    73 ms forward against 2 ms as a matmul).
    """
    if min(x.shape[1:3]) >= kernel.shape[0]:
        return jax.lax.conv_general_dilated(
            x, kernel, (1, 1), (pad, pad), dimension_numbers=("NHWC", "HWIO", "NHWC")
        )
    return patch_conv(x, kernel, 1, (pad, pad))


class SubpixelConvTranspose(nnx.ConvTranspose):
    """``nnx.ConvTranspose`` (square kernel and stride, SAME padding), computed densely.

    The stride-dilated input of a transposed convolution is mostly zeros: XLA multiplies them all
    and, on CPU, its gradients of that convolution are slow (4-10 GFLOP/s here against 50-80 for a
    stride-1 3x3 convolution). The same function is a stride-1 convolution of the undilated input
    with one sub-kernel per output phase (``stride**2 * Cout`` outputs, taps from
    :func:`subpixel_taps`), followed by depth-to-space. Parameters, their initialisation and names
    are those of ``nnx.ConvTranspose``, so checkpoints and exported models are unchanged.
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        kernel: int,
        stride: int,
        *,
        dtype: jnp.dtype | None = None,
        rngs: nnx.Rngs,
    ) -> None:
        """``dtype``: the computation's, as ``nnx.ConvTranspose``'s (None: inferred)."""
        super().__init__(
            in_features, out_features, (kernel, kernel), strides=stride, dtype=dtype, rngs=rngs
        )
        taps, self.tap_lo = subpixel_taps(kernel, stride)
        self.taps = tuple(map(tuple, taps.tolist()))  # static: not part of the model's state
        self.stride = stride

    def __call__(self, x: Array) -> Array:
        """(B, H, W, Cin) -> (B, sH, sW, Cout) in ``self.dtype`` (None: the promoted type of x
        and the parameters)."""
        s, lo = self.stride, self.tap_lo
        cout = self.kernel.shape[-1]
        D = len(self.taps[0])
        bias = self.bias[...] if self.bias is not None else None
        x, kernel, bias = self.promote_dtype((x, self.kernel[...], bias), dtype=self.dtype)
        y = stride1_conv(x, subpixel_kernel(kernel, self.taps), (-lo, D - 1 + lo))
        B, H, W, _ = y.shape
        y = (
            y.reshape(B, H, W, s, s, cout)
            .transpose(0, 1, 3, 2, 4, 5)
            .reshape(B, s * H, s * W, cout)
        )
        return y + bias if bias is not None else y
