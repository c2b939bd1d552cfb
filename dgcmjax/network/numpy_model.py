"""DGCM-Net inference in pure numpy: loads an exported ``model.npz``, needs no JAX.

The same network as :mod:`dgcmjax.network.flax_model` in evaluation mode (batch norm with its running
statistics, folded into the preceding convolution), written with im2col + BLAS matrix products.
Shapes for crop size S, descriptor size D; images NHWC float32:

- :meth:`NumpyDGCMNet.encode_geometry`: normals (B, S, S, 3) -> f (B, D) and the decoder's
  geometry skips (half their channels) at S/2 ... S/32.
- :meth:`NumpyDGCMNet.encode_vdnoc`: VD-NOC (B, S, S, 3) -> c (B, D) and its skips (half).
- :meth:`NumpyDGCMNet.decode`: [f_i, f_e, c_e] (B, 3D) with the skips -> V_{i;e} (B, S, S, 3).

Padding follows XLA's ``SAME`` exactly (for stride s and kernel k the total padding of an axis of
n is ``max((ceil(n/s) - 1) s + k - n, 0)``, the smaller half first), and the decoder's transposed
convolutions follow ``lax.conv_transpose`` (input dilated by the stride, kernel not flipped; run
channels first as sub-pixel convolutions, :mod:`dgcmjax.network.numpy_decoder`), so the outputs
match the Flax model to float32 rounding (tests/test_inference.py).
"""

from __future__ import annotations

import json
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dgcmjax.network.bundled import BUNDLED_MODEL
from dgcmjax.network.config import ModelConfig
from dgcmjax.network.numpy_decoder import DecoderCF
from dgcmjax.network.padding import max_pool_3x3_s2, same_padding

EXPORT_FORMAT = 1  # the version of the exported layout (dgcmjax.network.model_file) it reads
BATCH_NORM_EPSILON = 1e-5  # flax.nnx.BatchNorm's default
VDNOC_ENCODER_KERNELS = (5, 3, 3, 3, 3)  # dgcmjax.network.flax_model.VdnocEncoder.KERNELS
VDNOC_ENCODER_FEATURES = (128, 256, 256, 256, 256)  # ... .VdnocEncoder.FEATURES
HEADER_ARRAYS = (
    "format",
    "model_config",
    "step",
)  # the entries of a model file that are no weights


class ModelFileError(ValueError):
    """A model file that cannot be loaded; the message names the file and the fix."""


# ---------------------------------------------------------------------------------------------
# Layers
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Conv:
    """A SAME convolution (HWIO kernel, stride) with bias; batch norm already folded in."""

    kernel: np.ndarray  # (k, k, Cin, Cout) float32
    bias: np.ndarray  # (Cout,) float32
    stride: int = 1

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """(B, H, W, Cin) -> (B, ceil(H/s), ceil(W/s), Cout)."""
        k, _, cin, cout = self.kernel.shape
        s = self.stride
        B, H, W, _ = x.shape
        if k == 1:
            patches = x[:, ::s, ::s, :]
            out_shape = patches.shape[:3]
            y = patches.reshape(-1, cin) @ self.kernel.reshape(cin, cout)
            return (y + self.bias).reshape(*out_shape, cout)
        rows, cols = same_padding(H, k, s), same_padding(W, k, s)
        padded = np.pad(x, ((0, 0), rows, cols, (0, 0)))
        Ho, Wo = -(-H // s), -(-W // s)
        windows = np.lib.stride_tricks.sliding_window_view(padded, (k, k), axis=(1, 2))
        # (B, Ho, Wo, Cin, k, k) -> (B, Ho, Wo, k, k, Cin) to match the HWIO kernel's order.
        windows = windows[:, : (Ho - 1) * s + 1 : s, : (Wo - 1) * s + 1 : s]
        patches = np.ascontiguousarray(windows.transpose(0, 1, 2, 4, 5, 3))
        y = patches.reshape(B * Ho * Wo, k * k * cin) @ self.kernel.reshape(k * k * cin, cout)
        return (y + self.bias).reshape(B, Ho, Wo, cout)


def leaky(x: np.ndarray, slope: float) -> np.ndarray:
    return np.where(x >= 0, x, x * np.float32(slope))


def relu(x: np.ndarray) -> np.ndarray:
    return np.maximum(x, 0)


def half(x: np.ndarray) -> np.ndarray:
    """The first half of the channels (the decoder's skip connections)."""
    return x[..., : x.shape[-1] // 2]


# ---------------------------------------------------------------------------------------------
# Loading
# ---------------------------------------------------------------------------------------------
class _Weights:
    """The arrays of an exported file by module path, with batch norm folding."""

    def __init__(self, arrays: dict[str, np.ndarray], path: Path) -> None:
        self.arrays = arrays
        self.path = path

    def get(self, name: str) -> np.ndarray:
        try:
            return np.asarray(self.arrays[name], dtype=np.float32)
        except KeyError:
            raise ModelFileError(
                f"{self.path} has no array {name!r}: it was not exported by "
                "dgcmjax.commands.export_model from this version of the network; export the run again"
            ) from None

    def conv(self, module: str, stride: int = 1, bn: str | None = None) -> Conv:
        """The convolution at ``params/<module>``, with the batch norm ``bn`` folded in."""
        kernel = self.get(f"params/{module}/kernel")
        bias_name = f"params/{module}/bias"
        bias = self.get(bias_name) if bias_name in self.arrays else np.zeros(kernel.shape[-1])
        if bn is not None:
            scale = self.get(f"params/{bn}/scale") / np.sqrt(
                self.get(f"batch_stats/{bn}/var") + np.float32(BATCH_NORM_EPSILON)
            )
            bias = (
                self.get(f"params/{bn}/bias") + (bias - self.get(f"batch_stats/{bn}/mean")) * scale
            )
            kernel = kernel * scale
        return Conv(np.ascontiguousarray(kernel, np.float32), bias.astype(np.float32), stride)

    def dense(self, module: str) -> tuple[np.ndarray, np.ndarray]:
        return self.get(f"params/{module}/kernel"), self.get(f"params/{module}/bias")


def skip_channels(cfg: ModelConfig) -> list[tuple[int, int]]:
    """Per decoder level (coarse to fine) the channels of its (geometry, VD-NOC) skip halves."""
    c = cfg.channels
    geometry = [c(64), 4 * c(64), 4 * c(128), c(256), c(256)]  # encoder outputs, S/2 ... S/32
    vdnoc = [c(f) for f in VDNOC_ENCODER_FEATURES]
    return [(geometry[4 - level] // 2, vdnoc[4 - level] // 2) for level in range(5)]


def variable_shapes(cfg: ModelConfig) -> dict[str, tuple[int, ...]]:
    """The shape of every array a model file of network ``cfg`` holds, by name
    (``params/<module path>``, ``batch_stats/<module path>``), as
    :class:`dgcmjax.network.flax_model.DGCMNet` makes them (kernels HWIO or (in, out))."""
    c = cfg.channels
    shapes: dict[str, tuple[int, ...]] = {}

    def conv(module: str, k: int, cin: int, cout: int, bias: bool = True) -> None:
        shapes[f"params/{module}/kernel"] = (k, k, cin, cout)
        if bias:
            shapes[f"params/{module}/bias"] = (cout,)

    def dense(module: str, n_in: int, n_out: int) -> None:
        shapes[f"params/{module}/kernel"] = (n_in, n_out)
        shapes[f"params/{module}/bias"] = (n_out,)

    def batch_norm(module: str, n: int) -> None:
        for name in ("scale", "bias"):
            shapes[f"params/{module}/{name}"] = (n,)
        for name in ("mean", "var"):
            shapes[f"batch_stats/{module}/{name}"] = (n,)

    S, D = cfg.crop_size, cfg.descriptor_dim
    conv("geometry/stem", 7, 3, c(64), bias=False)
    batch_norm("geometry/stem_bn", c(64))
    cin, b = c(64), 0
    for stage, (mid, blocks) in enumerate(zip((c(64), c(128)), cfg.resnet_blocks, strict=True)):
        for k in range(blocks):
            m = f"geometry/blocks/{b}"
            conv(f"{m}/conv1", 1, cin, mid, bias=False)
            batch_norm(f"{m}/bn1", mid)
            conv(f"{m}/conv2", 3, mid, mid, bias=False)
            batch_norm(f"{m}/bn2", mid)
            conv(f"{m}/conv3", 1, mid, 4 * mid, bias=False)
            batch_norm(f"{m}/bn3", 4 * mid)
            if (stage == 1 and k == 0) or cin != 4 * mid:
                conv(f"{m}/project", 1, cin, 4 * mid, bias=False)
                batch_norm(f"{m}/bn_project", 4 * mid)
            cin, b = 4 * mid, b + 1
    conv("geometry/head/0", 3, cin, c(256))
    conv("geometry/head/1", 3, c(256), c(256))
    conv("geometry/head/2", 2, c(256), c(128))
    dense("geometry/dense1", c(128) * (S // 64) ** 2, c(256))
    dense("geometry/dense2", c(256), D)
    cin = 3
    for k, (kernel, features) in enumerate(
        zip(VDNOC_ENCODER_KERNELS, VDNOC_ENCODER_FEATURES, strict=True)
    ):
        conv(f"vdnoc/convs/{k}", kernel, cin, cfg.channels(features))
        cin = cfg.channels(features)
    dense("vdnoc/dense", cin * (S // 32) ** 2, D)
    base = S // 32
    cin = 2048 // (base * base)
    dense("decoder/dense", 3 * D, base * base * cin)
    for level, features in enumerate(cfg.decoder_features):
        cg, cv = skip_channels(cfg)[level]
        cout = c(features)
        conv(f"decoder/ups/{level}", 5, cin + cg + cv, cout)
        conv(f"decoder/convs/{level}", 3, cout, cout)
        cin = cout
    conv("decoder/out", 3, cin, 3)
    return shapes


def _checked_config(arrays: dict[str, np.ndarray], path: Path) -> ModelConfig:
    """The file's ``model_config``; ModelFileError naming what is wrong with it."""
    fix = "export the run again with `python -m dgcmjax.commands.export_model`"
    entry = arrays["model_config"]
    if entry.dtype.kind != "U" or entry.ndim != 0:
        raise ModelFileError(
            f"{path}: model_config must be one JSON text, got a {entry.dtype} array of shape "
            f"{entry.shape}: {fix}"
        )
    try:
        return ModelConfig.from_json(str(entry))
    except json.JSONDecodeError as error:
        raise ModelFileError(f"{path}: model_config is not valid JSON ({error}): {fix}") from None
    except (ValueError, TypeError) as error:
        raise ModelFileError(f"{path}: model_config field: {error}: {fix}") from None


def _check_arrays(cfg: ModelConfig, arrays: dict[str, np.ndarray], path: Path) -> None:
    """ModelFileError unless the file holds exactly the arrays of network ``cfg``, each of its
    shape, floating point and finite; the message names the first array that is not."""
    fix = "export the run again with `python -m dgcmjax.commands.export_model`"
    expected = variable_shapes(cfg)
    missing = sorted(set(expected) - set(arrays))
    extra = sorted(set(arrays) - set(expected) - set(HEADER_ARRAYS))
    if missing or extra:
        raise ModelFileError(
            f"{path} does not hold the arrays of its model_config {cfg}: missing {missing[:5]}"
            f"{' ...' if len(missing) > 5 else ''}, unexpected {extra[:5]}"
            f"{' ...' if len(extra) > 5 else ''}: the config and the weights come from different "
            f"networks; {fix}"
        )
    for name, shape in expected.items():
        a = arrays[name]
        if a.shape != shape:
            raise ModelFileError(
                f"{path}: array {name} has shape {a.shape}, but its model_config {cfg} makes it "
                f"{shape}: {fix}"
            )
        if a.dtype.kind != "f":
            raise ModelFileError(f"{path}: array {name} is {a.dtype}, not floating point: {fix}")
        if not np.isfinite(a).all():
            raise ModelFileError(f"{path}: array {name} holds NaN or inf values: {fix}")


def read_model_file(path: str | Path) -> tuple[ModelConfig, dict[str, np.ndarray], int]:
    """(config, arrays, training step) of an exported ``model.npz``, validated: the header
    entries, the config's JSON and fields, and every array's name, shape and values against the
    config (ModelFileError naming the entry, array or field and the fix)."""
    path = Path(path)
    if not path.is_file():
        raise ModelFileError(
            f"model file {path} does not exist: leave --model out for the bundled model "
            f"({BUNDLED_MODEL}) or pass a file written by `python -m dgcmjax.commands.export_model`"
        )
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {name: z[name] for name in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as error:
        raise ModelFileError(
            f"{path} is not a readable model file ({error}); export it again with "
            "`python -m dgcmjax.commands.export_model`"
        ) from None
    if "format" not in arrays or "model_config" not in arrays:
        raise ModelFileError(
            f"{path} is not a dgcmjax model (no format / model_config entries); "
            "export one with `python -m dgcmjax.commands.export_model --workdir RUN "
            "--out model.npz`"
        )
    header = {}
    for name in ("format", "step"):
        entry = arrays.get(name, np.array(-1))
        if entry.ndim != 0 or entry.dtype.kind not in "iu":
            raise ModelFileError(
                f"{path}: {name} must be one integer, got a {entry.dtype} array of shape "
                f"{entry.shape}: export it again with `python -m dgcmjax.commands.export_model`"
            )
        header[name] = int(entry)
    if header["format"] != EXPORT_FORMAT:
        raise ModelFileError(
            f"{path} has export format {header['format']}, this dgcmjax reads "
            f"{EXPORT_FORMAT}: export it again with this version"
        )
    config = _checked_config(arrays, path)
    _check_arrays(config, arrays, path)
    return config, arrays, header["step"]


# ---------------------------------------------------------------------------------------------
# The network
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Bottleneck:
    """ResNet bottleneck with its batch norms folded: 1x1 -> 3x3 (stride) -> 1x1 + shortcut."""

    conv1: Conv
    conv2: Conv
    conv3: Conv
    project: Conv | None

    def __call__(self, x: np.ndarray) -> np.ndarray:
        y = self.conv3(relu(self.conv2(relu(self.conv1(x)))))
        return relu(y + (x if self.project is None else self.project(x)))


class NumpyDGCMNet:
    """The exported network in numpy (evaluation mode). See the module docstring for shapes.

    Attributes:
        config: the network's :class:`ModelConfig`.
        step: the training step the weights come from (-1 when unknown).
        path: the file it was loaded from.
    """

    backend = "numpy"

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.config, arrays, self.step = read_model_file(self.path)
        w = _Weights(arrays, self.path)
        cfg = self.config
        self.stem = w.conv("geometry/stem", 2, bn="geometry/stem_bn")
        self.blocks: list[Bottleneck] = []
        first_of_stage = {0, cfg.resnet_blocks[0]}
        for b in range(sum(cfg.resnet_blocks)):
            m = f"geometry/blocks/{b}"
            stride = 2 if b == cfg.resnet_blocks[0] else 1
            project = None
            if b in first_of_stage and f"params/{m}/project/kernel" in arrays:
                project = w.conv(f"{m}/project", stride, bn=f"{m}/bn_project")
            self.blocks.append(
                Bottleneck(
                    w.conv(f"{m}/conv1", 1, bn=f"{m}/bn1"),
                    w.conv(f"{m}/conv2", stride, bn=f"{m}/bn2"),
                    w.conv(f"{m}/conv3", 1, bn=f"{m}/bn3"),
                    project,
                )
            )
        self.stage_end = cfg.resnet_blocks[0]  # conv2_x ends after this many blocks
        self.head = [w.conv(f"geometry/head/{k}", 2) for k in range(3)]
        self.geometry_dense = [w.dense("geometry/dense1"), w.dense("geometry/dense2")]
        self.vdnoc_convs = [w.conv(f"vdnoc/convs/{k}", 2) for k in range(5)]
        self.vdnoc_dense = w.dense("vdnoc/dense")
        self.decoder_dense = w.dense("decoder/dense")
        ups = [w.dense(f"decoder/ups/{k}") for k in range(5)]  # (kernel, bias)
        convs = [w.conv(f"decoder/convs/{k}") for k in range(5)]
        out = w.conv("decoder/out")
        self.decoder = DecoderCF(
            ups,
            skip_channels(cfg),
            [(c.kernel, c.bias) for c in convs],
            (out.kernel, out.bias),
            cfg.leaky_slope,
        )

    def _check(self, x: np.ndarray, name: str) -> np.ndarray:
        S = self.config.crop_size
        x = np.asarray(x, dtype=np.float32)
        if x.ndim != 4 or x.shape[1:] != (S, S, 3):
            raise ValueError(f"{name} must be (B, {S}, {S}, 3) for this model, got {x.shape}")
        return x

    def encode_geometry(self, normals: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """Normals (B, S, S, 3) -> f (B, D) float32 and the geometry skips the decoder takes
        (half their channels), fine to coarse: S/2, S/4, S/8, S/16, S/32."""
        slope = self.config.leaky_slope
        x = relu(self.stem(self._check(normals, "normals")))
        skips = [x]
        x = max_pool_3x3_s2(x, np)
        for b, block in enumerate(self.blocks):
            x = block(x)
            if b + 1 in (self.stage_end, len(self.blocks)):
                skips.append(x)
        for k, conv in enumerate(self.head):
            x = leaky(conv(x), slope)
            if k < 2:
                skips.append(x)
        (k1, b1), (k2, b2) = self.geometry_dense
        x = leaky(x.reshape(x.shape[0], -1) @ k1 + b1, slope)
        return np.tanh(x @ k2 + b2), [np.ascontiguousarray(half(s)) for s in skips]

    def encode(self, normals: np.ndarray) -> np.ndarray:
        """Descriptors f (B, D) of normals crops (B, S, S, 3)."""
        return self.encode_geometry(normals)[0]

    def encode_vdnoc(self, vdnoc: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        """VD-NOC (B, S, S, 3) -> c (B, D) float32 and its skips (half channels), S/2 ... S/32."""
        slope = self.config.leaky_slope
        x = self._check(vdnoc, "vdnoc")
        skips = []
        for conv in self.vdnoc_convs:
            x = leaky(conv(x), slope)
            skips.append(np.ascontiguousarray(half(x)))
        kernel, bias = self.vdnoc_dense
        return leaky(x.reshape(x.shape[0], -1) @ kernel + bias, slope), skips

    def decode(
        self,
        f_i: np.ndarray,
        f_e: np.ndarray,
        c_e: np.ndarray,
        geometry_skips: Sequence[np.ndarray],
        vdnoc_skips: Sequence[np.ndarray],
    ) -> np.ndarray:
        """V_{i;e} (B, S, S, 3) in [-1, 1] from f_i, f_e, c_e (B, D) and the skips (half
        channels, fine to coarse) of i's geometry encoder and e's VD-NOC encoder. Skips with a
        batch of 1 are broadcast over B (one input against many experiences)."""
        slope = self.config.leaky_slope
        B = f_e.shape[0]
        base = self.config.crop_size // 32
        code = np.concatenate([np.broadcast_to(f_i, f_e.shape), f_e, c_e], axis=-1)
        kernel, bias = self.decoder_dense
        x = leaky(code.astype(np.float32) @ kernel + bias, slope).reshape(B, base, base, -1)
        return self.decoder(x, geometry_skips, vdnoc_skips)
