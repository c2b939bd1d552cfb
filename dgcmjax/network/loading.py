"""One entry point for inference: ``load_model(path, backend)`` -> numpy or JAX network.

Both backends load the same exported ``model.npz`` and offer the same methods
(``encode_geometry``, ``encode``, ``encode_vdnoc``, ``decode``; numpy arrays in and out; see
:mod:`dgcmjax.network.numpy_model` for the shapes). ``"numpy"`` (the default) needs no JAX;
``"jax"`` compiles the Flax model with ``jax.jit`` for users with an accelerator. The model files
shipped in the package: :mod:`dgcmjax.network.bundled`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Protocol

import numpy as np

from dgcmjax.network.config import ModelConfig

BACKENDS = ("numpy", "jax")
NUMPY_MODULE = "dgcmjax.network.numpy_model"  # the module that runs the network with no JAX


class InferenceModel(Protocol):
    config: ModelConfig
    backend: str
    step: int
    path: Path

    def encode_geometry(self, normals: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]: ...

    def encode(self, normals: np.ndarray) -> np.ndarray: ...

    def encode_vdnoc(self, vdnoc: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]: ...

    def decode(
        self,
        f_i: np.ndarray,
        f_e: np.ndarray,
        c_e: np.ndarray,
        geometry_skips: Sequence[np.ndarray],
        vdnoc_skips: Sequence[np.ndarray],
    ) -> np.ndarray: ...


def load_model(path: str | Path, backend: str = "numpy") -> InferenceModel:
    """The network of an exported ``model.npz`` on ``backend`` ("numpy" or "jax")."""
    if backend == "numpy":
        from dgcmjax.network.numpy_model import NumpyDGCMNet

        return NumpyDGCMNet(path)
    if backend == "jax":
        from dgcmjax.network.jax_model import JaxDGCMNet

        return JaxDGCMNet(path)
    raise ValueError(f"unknown inference backend {backend!r}: choose one of {BACKENDS}")


def model_fingerprint(path: str | Path) -> str:
    """A short content hash of a model file (an experience database is tied to its model)."""
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()[:16]
