"""DGCM-Net in Flax NNX: geometry encoder, VD-NOC encoder and VD-NOC decoder (paper section III-B).

Shapes for crop size S (a multiple of 32) and width multiplier w (1.0 = the paper):

- Geometry encoder, input normals (B, S, S, 3): ResNet-50 through conv3_x (conv1 7x7/2, max-pool,
  ``resnet_blocks`` bottlenecks per stage; ReLU and batch norm as in ResNet), giving
  (B, S/8, S/8, 512w); then convs k = [3, 3, 2], f = [256, 256, 128] w, stride 2, LeakyReLU;
  flatten; dense 256w, LeakyReLU; dense ``descriptor_dim``, tanh -> f (B, 256).
- VD-NOC encoder, input VD-NOC (B, S, S, 3): convs k = [5, 3, 3, 3, 3],
  f = [128, 256, 256, 256, 256] w, stride 2, LeakyReLU; flatten; dense ``descriptor_dim`` -> c.
- Decoder, input [f_i, f_e, c_e]: dense 2048, LeakyReLU, reshaped to (S/32, S/32, .); five blocks
  of (concatenate skips, transposed conv 5x5 / 2, conv 3x3), LeakyReLU; conv 3x3 to 3 channels,
  tanh -> V (B, S, S, 3).

Skips: at each resolution the decoder concatenates the first half of the channels of the layer of
that resolution of the geometry encoder run on the *input* i (spatially aligned with the output)
and of the VD-NOC encoder run on the *experience* e. The paper says "the encoders' intermediate
layers" without naming which image's; this is the reading that keeps skips aligned with both
sources.

Compute dtype (``dtype``, ``"float32"`` or ``"bfloat16"``; not part of :class:`ModelConfig`, so
model files and the numpy path never see it): every convolution and dense layer casts its input
and kernel to it and returns it, batch norm computes its statistics in float32 and returns it, so
activations and skips travel in it; the parameters and batch statistics stay float32, and the
network's outputs (descriptors f, codes c, decoded V) are float32, cast before their last
activation.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
from flax import nnx

from dgcmjax.network import grouped
from dgcmjax.network.batch_norm import BatchNorm
from dgcmjax.network.config import ModelConfig
from dgcmjax.network.conv import Conv, SubpixelConvTranspose
from dgcmjax.network.pooling import max_pool_3x3_s2

Array = jax.Array

#: The compute dtypes a network can run in (``config.compute_dtype``).
COMPUTE_DTYPES = ("float32", "bfloat16")
OUTPUT_DTYPE = jnp.float32  # descriptors, codes and decoded VD-NOC, whatever the compute dtype


def compute_dtype(name: Any) -> jnp.dtype:
    """The dtype named ``name`` (one of :data:`COMPUTE_DTYPES`, or such a dtype); ValueError
    naming the choices otherwise."""
    try:
        dtype = jnp.dtype(name)
    except TypeError:
        dtype = None
    if dtype is None or dtype.name not in COMPUTE_DTYPES:
        raise ValueError(f"compute dtype {name!r}: choose one of {COMPUTE_DTYPES}")
    return dtype


def conv(
    cfg: ModelConfig,
    cin: int,
    cout: int,
    kernel: int,
    strides: int = 1,
    *,
    use_bias: bool = True,
    dtype: jnp.dtype,
    rngs: nnx.Rngs,
) -> Conv:
    """A SAME-padded square convolution computing in ``dtype`` (one place to change how every
    convolution is made)."""
    return Conv(
        cin, cout, (kernel, kernel), strides=strides, use_bias=use_bias, dtype=dtype, rngs=rngs
    )


def leaky(x: Array, slope: float) -> Array:
    return jax.nn.leaky_relu(x, slope)


def half(x: Array) -> Array:
    """The first half of the channels (the paper's skip connections)."""
    return x[..., : x.shape[-1] // 2]


class Bottleneck(nnx.Module):
    """ResNet bottleneck: 1x1 -> 3x3 (stride) -> 1x1 (x4), batch norm, projection shortcut."""

    def __init__(
        self,
        cfg: ModelConfig,
        cin: int,
        mid: int,
        stride: int,
        *,
        dtype: jnp.dtype = jnp.float32,
        rngs: nnx.Rngs,
    ) -> None:
        cout = 4 * mid
        d = dtype
        self.conv1 = conv(cfg, cin, mid, 1, use_bias=False, dtype=d, rngs=rngs)
        self.bn1 = BatchNorm(mid, relu=True, dtype=d, rngs=rngs)
        self.conv2 = conv(cfg, mid, mid, 3, stride, use_bias=False, dtype=d, rngs=rngs)
        self.bn2 = BatchNorm(mid, relu=True, dtype=d, rngs=rngs)
        self.conv3 = conv(cfg, mid, cout, 1, use_bias=False, dtype=d, rngs=rngs)
        self.bn3 = BatchNorm(cout, scale_init=nnx.initializers.zeros, dtype=d, rngs=rngs)
        self.project = nnx.data(None)
        if stride != 1 or cin != cout:
            self.project = conv(cfg, cin, cout, 1, stride, use_bias=False, dtype=d, rngs=rngs)
            self.bn_project = BatchNorm(cout, dtype=d, rngs=rngs)

    def __call__(self, x: Array) -> Array:
        """(B, H, W, cin) -> (B, H / stride, W / stride, 4 mid), in the compute dtype."""
        y = self.bn2(self.conv2(self.bn1(self.conv1(x))))
        y = self.bn3(self.conv3(y))
        shortcut = x if self.project is None else self.bn_project(self.project(x))
        return jax.nn.relu(y + shortcut)


class GeometryEncoder(nnx.Module):
    """Normals (B, S, S, 3) -> descriptor f (B, D) float32 and skips at S/2, S/4, S/8, S/16,
    S/32 (in ``dtype``)."""

    def __init__(self, cfg: ModelConfig, *, dtype: jnp.dtype = jnp.float32, rngs: nnx.Rngs) -> None:
        c = cfg.channels
        d = dtype
        self.cfg = cfg
        self.stem = conv(cfg, 3, c(64), 7, 2, use_bias=False, dtype=d, rngs=rngs)
        self.stem_bn = BatchNorm(c(64), relu=True, dtype=d, rngs=rngs)
        stages = []
        cin = c(64)
        for stage, (mid, blocks) in enumerate(zip((c(64), c(128)), cfg.resnet_blocks, strict=True)):
            for b in range(blocks):
                stride = 2 if (stage == 1 and b == 0) else 1
                stages.append(Bottleneck(cfg, cin, mid, stride, dtype=d, rngs=rngs))
                cin = 4 * mid
            stages.append(None)  # stage boundary (a skip is tapped here)
        self.blocks = nnx.List([b for b in stages if b is not None])
        self.stage_ends = tuple(
            i - k for k, i in enumerate(i for i, b in enumerate(stages) if b is None)
        )
        self.head = nnx.List(
            [
                conv(cfg, cin, c(256), 3, 2, dtype=d, rngs=rngs),
                conv(cfg, c(256), c(256), 3, 2, dtype=d, rngs=rngs),
                conv(cfg, c(256), c(128), 2, 2, dtype=d, rngs=rngs),
            ]
        )
        flat = c(128) * (cfg.crop_size // 64) ** 2
        self.dense1 = nnx.Linear(flat, c(256), dtype=d, rngs=rngs)
        self.dense2 = nnx.Linear(c(256), cfg.descriptor_dim, dtype=d, rngs=rngs)

    def __call__(self, x: Array) -> tuple[Array, list[Array]]:
        slope = self.cfg.leaky_slope
        x = self.stem_bn(self.stem(x))
        skips = [x]  # S/2
        x = max_pool_3x3_s2(x)
        for i, block in enumerate(self.blocks):
            x = block(x)
            if i + 1 in self.stage_ends:
                skips.append(x)  # S/4 (conv2_x), S/8 (conv3_x)
        for k, conv in enumerate(self.head):
            x = leaky(conv(x), slope)
            if k < 2:
                skips.append(x)  # S/16, S/32
        x = leaky(self.dense1(x.reshape(x.shape[0], -1)), slope)
        return jnp.tanh(self.dense2(x).astype(OUTPUT_DTYPE)), skips


class VdnocEncoder(nnx.Module):
    """VD-NOC (B, S, S, 3) -> code c (B, D) float32 and skips at S/2 ... S/32 (in ``dtype``)."""

    KERNELS = (5, 3, 3, 3, 3)
    FEATURES = (128, 256, 256, 256, 256)

    def __init__(self, cfg: ModelConfig, *, dtype: jnp.dtype = jnp.float32, rngs: nnx.Rngs) -> None:
        self.cfg = cfg
        convs = []
        cin = 3
        for k, f in zip(self.KERNELS, self.FEATURES, strict=True):
            convs.append(conv(cfg, cin, cfg.channels(f), k, 2, dtype=dtype, rngs=rngs))
            cin = cfg.channels(f)
        self.convs = nnx.List(convs)
        flat = cin * (cfg.crop_size // 32) ** 2
        self.dense = nnx.Linear(flat, cfg.descriptor_dim, dtype=dtype, rngs=rngs)

    def __call__(self, x: Array) -> tuple[Array, list[Array]]:
        skips = []
        for conv in self.convs:
            x = leaky(conv(x), self.cfg.leaky_slope)
            skips.append(x)
        code = self.dense(x.reshape(x.shape[0], -1)).astype(OUTPUT_DTYPE)
        return leaky(code, self.cfg.leaky_slope), skips


class Decoder(nnx.Module):
    """[f_i, f_e, c_e] (B, 3D) and skips -> VD-NOC of i in e's frame (B, S, S, 3) float32."""

    def __init__(
        self,
        cfg: ModelConfig,
        geometry_skip_channels: Sequence[int],
        vdnoc_skip_channels: Sequence[int],
        *,
        dtype: jnp.dtype = jnp.float32,
        rngs: nnx.Rngs,
    ) -> None:
        self.cfg = cfg
        base = cfg.crop_size // 32
        self.base_channels = 2048 // (base * base)
        features = base * base * self.base_channels
        self.dense = nnx.Linear(3 * cfg.descriptor_dim, features, dtype=dtype, rngs=rngs)
        ups, convs = [], []
        cin = self.base_channels
        # Skips from coarse to fine: S/32, S/16, S/8, S/4, S/2.
        for level, f in enumerate(cfg.decoder_features):
            skip = geometry_skip_channels[4 - level] // 2 + vdnoc_skip_channels[4 - level] // 2
            cout = cfg.channels(f)
            ups.append(SubpixelConvTranspose(cin + skip, cout, 5, 2, dtype=dtype, rngs=rngs))
            convs.append(conv(cfg, cout, cout, 3, dtype=dtype, rngs=rngs))
            cin = cout
        self.ups = nnx.List(ups)
        self.convs = nnx.List(convs)
        self.out = conv(cfg, cin, 3, 3, dtype=dtype, rngs=rngs)

    def __call__(
        self, code: Array, geometry_skips: Sequence[Array], vdnoc_skips: Sequence[Array]
    ) -> Array:
        """V (B, S, S, 3) from the code (B, 3D) and the encoders' full skips (fine to coarse)."""
        return self.from_halves(
            code, [half(s) for s in geometry_skips], [half(s) for s in vdnoc_skips]
        )

    def from_halves(
        self, code: Array, geometry_halves: Sequence[Array], vdnoc_halves: Sequence[Array]
    ) -> Array:
        """As ``__call__`` with the skips already cut to their first half of channels (what
        an experience database caches; cast to the compute dtype here)."""
        slope = self.cfg.leaky_slope
        base = self.cfg.crop_size // 32
        x = leaky(self.dense(code), slope).reshape(code.shape[0], base, base, self.base_channels)
        for level, (up, conv) in enumerate(zip(self.ups, self.convs, strict=True)):
            skips = [s[4 - level].astype(x.dtype) for s in (geometry_halves, vdnoc_halves)]
            x = jnp.concatenate([x, *skips], axis=-1)
            x = leaky(conv(leaky(up(x), slope)), slope)
        return jnp.tanh(self.out(x).astype(OUTPUT_DTYPE))


class DGCMNet(nnx.Module):
    """The whole network. ``encode`` gives descriptors; ``__call__`` a pair's VD-NOC.

    ``dtype``: the compute dtype (:func:`compute_dtype`: ``"float32"``, ``"bfloat16"`` or such
    a dtype); parameters and statistics are float32 and initialised alike whatever it is."""

    def __init__(self, cfg: ModelConfig, *, rngs: nnx.Rngs, dtype: Any = "float32") -> None:
        self.cfg = cfg
        self.dtype = d = compute_dtype(dtype)
        self.geometry = GeometryEncoder(cfg, dtype=d, rngs=rngs)
        self.vdnoc = VdnocEncoder(cfg, dtype=d, rngs=rngs)
        c = cfg.channels
        geometry_channels = [c(64), 4 * c(64), 4 * c(128), c(256), c(256)]
        vdnoc_channels = [cfg.channels(f) for f in VdnocEncoder.FEATURES]
        self.decoder = Decoder(cfg, geometry_channels, vdnoc_channels, dtype=d, rngs=rngs)

    def encode(self, normals: Array) -> Array:
        """Descriptors f (B, D) float32 of normals crops (B, S, S, 3)."""
        return self.geometry(normals)[0]

    def __call__(
        self,
        normals_i: Array,
        normals_e: Array,
        vdnoc_e: Array,
        decode: int | None = None,
        groups: int = 1,
    ):
        """Descriptors f_i, f_e (B, D) and the predicted V_{i;e} (P, S, S, 3), all float32, of
        the first ``decode`` pairs (all when None; training decodes only its positive pairs).

        Both images of every pair go through the geometry encoder as one batch (2B). ``groups``:
        the batch is that many blocks of rows (one per device) and "first" means first in each
        block (:mod:`dgcmjax.network.grouped`), so that no row changes device.
        """
        B = normals_i.shape[0]
        P = B if decode is None else decode
        f, skips = self.geometry(grouped.concat([normals_i, normals_e], groups))
        f_i, f_e = grouped.split(f, [B, B], groups)
        c_e, skips_e = self.vdnoc(grouped.head(vdnoc_e, P, groups))
        first = [grouped.head(x, P, groups) for x in (f_i, f_e)]
        code = jnp.concatenate([*first, c_e], axis=-1)
        skips_i = [grouped.head(grouped.split(s, [B, B], groups)[0], P, groups) for s in skips]
        v = self.decoder(code, skips_i, skips_e)
        return f_i, f_e, v
