"""ImageNet initialisation of the geometry encoder's ResNet-50 part, from a local file.

Nothing is downloaded. The file format is an ``.npz`` holding a torchvision ResNet-50 state dict
under its own names and layouts (only the layers DGCM-Net uses are read): ``conv1.weight``
(64, 3, 7, 7) OIHW, ``bn1.{weight,bias,running_mean,running_var}``, and for
``layer1.{0..2}`` and ``layer2.{0..3}``: ``conv{1,2,3}.weight``, ``bn{1,2,3}.*``,
``downsample.0.weight`` and ``downsample.1.*`` on the first block of each layer. Make one from
torchvision's ``resnet50`` weights file (needs ``torch``) with

    python -m dgcmjax.commands.convert_imagenet --torch resnet50-0676ba61.pth --out resnet50_imagenet.npz

and train with ``--config.imagenet_weights=resnet50_imagenet.npz``. The weights fit the paper's
ResNet (width 1.0, blocks (3, 4)) only. Padding differs slightly from torchvision's (XLA's SAME
pads the 7x7/2 stem and the max-pool asymmetrically), so features are close to, not identical
with, torchvision's.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from flax import nnx

from dgcmjax.network.flax_model import ModelConfig

BN_FIELDS = {"scale": "weight", "bias": "bias"}
BN_STATS = {"mean": "running_mean", "var": "running_var"}


class ImageNetWeightsError(ValueError):
    """A weights file that does not fit; the message says what is wrong."""


def _layer_names(cfg: ModelConfig) -> list[tuple[int, str]]:
    """(index into GeometryEncoder.blocks, torchvision prefix) of every bottleneck."""
    names = []
    k = 0
    for layer, blocks in zip((1, 2), cfg.resnet_blocks, strict=True):
        for b in range(blocks):
            names.append((k, f"layer{layer}.{b}"))
            k += 1
    return names


def _modules(cfg: ModelConfig) -> list[tuple[tuple, str, str]]:
    """(our path under geometry, our kind 'conv'|'bn', torchvision prefix) for every layer."""
    out: list[tuple[tuple, str, str]] = [(("stem",), "conv", "conv1"), (("stem_bn",), "bn", "bn1")]
    for k, prefix in _layer_names(cfg):
        for i in (1, 2, 3):
            out.append((("blocks", k, f"conv{i}"), "conv", f"{prefix}.conv{i}"))
            out.append((("blocks", k, f"bn{i}"), "bn", f"{prefix}.bn{i}"))
        if prefix.endswith(".0"):
            out.append((("blocks", k, "project"), "conv", f"{prefix}.downsample.0"))
            out.append((("blocks", k, "bn_project"), "bn", f"{prefix}.downsample.1"))
    return out


def _get(tree: dict, path: tuple) -> dict:
    for key in path:
        tree = tree[key]
    return tree


def load(path: str | Path) -> dict[str, np.ndarray]:
    path = Path(path)
    if not path.is_file():
        raise ImageNetWeightsError(f"ImageNet weights file {path} does not exist")
    try:
        with np.load(path) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError) as err:
        raise ImageNetWeightsError(f"{path} is not an .npz weights file ({err})") from err


def apply(
    params: nnx.State,
    batch_stats: nnx.State,
    weights: dict[str, np.ndarray],
    cfg: ModelConfig,
    source: str = "the weights",
) -> None:
    """Overwrite the geometry encoder's ResNet layers in ``params``/``batch_stats`` in place."""
    if cfg.width != 1.0 or tuple(cfg.resnet_blocks) != (3, 4):
        raise ImageNetWeightsError(
            f"ImageNet ResNet-50 weights fit width 1.0 and resnet_blocks (3, 4), not width "
            f"{cfg.width} and blocks {cfg.resnet_blocks}: use the paper's model config or "
            "random initialisation"
        )
    p, b = nnx.to_pure_dict(params), nnx.to_pure_dict(batch_stats)
    for ours, kind, prefix in _modules(cfg):
        target_p = _get(p["geometry"], ours)
        names = {"kernel": "weight"} if kind == "conv" else BN_FIELDS
        for field, theirs in names.items():
            key = f"{prefix}.{theirs}"
            if key not in weights:
                raise ImageNetWeightsError(
                    f"{source} has no {key!r}: it is not a torchvision ResNet-50 state dict"
                )
            value = weights[key]
            if kind == "conv":
                value = value.transpose(2, 3, 1, 0)  # OIHW -> HWIO
            if value.shape != target_p[field].shape:
                raise ImageNetWeightsError(
                    f"{source}: {key} has shape {value.shape}, the model "
                    f"needs {target_p[field].shape}"
                )
            target_p[field] = value.astype(np.float32)
        if kind == "bn":
            target_b = _get(b["geometry"], ours)
            for field, theirs in BN_STATS.items():
                target_b[field] = weights[f"{prefix}.{theirs}"].astype(np.float32)
    nnx.replace_by_pure_dict(params, p)
    nnx.replace_by_pure_dict(batch_stats, b)


def convert_torch(src: Path, out: Path) -> Path:
    """torchvision ``resnet50`` ``.pth`` -> the ``.npz`` format above (needs ``torch``)."""
    try:
        import torch
    except ImportError as err:
        raise SystemExit("converting a .pth file needs PyTorch: pip install torch") from err
    state = torch.load(src, map_location="cpu", weights_only=True)
    arrays = {
        k: v.numpy() for k, v in state.items() if k.startswith(("conv1", "bn1", "layer1", "layer2"))
    }
    np.savez(out, **arrays)
    return out
