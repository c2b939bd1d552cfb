"""The exported network under JAX, behind the interface of :class:`dgcmjax.network.numpy_model.NumpyDGCMNet`.

For users with an accelerator: the same ``model.npz``, the same methods and shapes, each a
``jax.jit`` function of the Flax model in evaluation mode; inputs and outputs are numpy arrays.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import jax.numpy as jnp
import numpy as np
from flax import nnx

from dgcmjax.network import xla_cpu
from dgcmjax.network.flax_model import DGCMNet, half
from dgcmjax.network.model_file import restore_arrays
from dgcmjax.network.numpy_model import ModelFileError, read_model_file


class JaxDGCMNet:
    """``model.npz`` as a jitted Flax model. Same methods as ``NumpyDGCMNet``."""

    backend = "jax"

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.config, arrays, self.step = read_model_file(self.path)
        model = nnx.eval_shape(lambda: DGCMNet(self.config, rngs=nnx.Rngs(0)))  # no init
        graphdef, params, batch_stats = nnx.split(model, nnx.Param, nnx.BatchStat)
        try:
            restore_arrays(params, arrays, "params")
            restore_arrays(batch_stats, arrays, "batch_stats")
        except ValueError as error:
            raise ModelFileError(
                f"{self.path} does not fit its own model config: {error}"
            ) from None
        model = nnx.merge(graphdef, params, batch_stats)
        model.eval()
        graphdef, state = nnx.split(model)

        def geometry(state, normals):
            f, skips = nnx.merge(graphdef, state).geometry(normals)
            return f, [half(s) for s in skips]

        def vdnoc(state, x):
            c, skips = nnx.merge(graphdef, state).vdnoc(x)
            return c, [half(s) for s in skips]

        def decode(state, f_i, f_e, c_e, geometry_skips, vdnoc_skips):
            decoder = nnx.merge(graphdef, state).decoder
            B = f_e.shape[0]
            code = jnp.concatenate([jnp.broadcast_to(f_i, f_e.shape), f_e, c_e], axis=-1)
            geometry_skips = [jnp.broadcast_to(s, (B, *s.shape[1:])) for s in geometry_skips]
            vdnoc_skips = [jnp.broadcast_to(s, (B, *s.shape[1:])) for s in vdnoc_skips]
            return decoder.from_halves(code, geometry_skips, vdnoc_skips)

        self._state = state
        self._geometry = xla_cpu.jit(geometry)
        self._vdnoc = xla_cpu.jit(vdnoc)
        self._decode = xla_cpu.jit(decode)

    def encode_geometry(self, normals: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        f, skips = self._geometry(self._state, jnp.asarray(normals, jnp.float32))
        return np.asarray(f), [np.asarray(s) for s in skips]

    def encode(self, normals: np.ndarray) -> np.ndarray:
        return self.encode_geometry(normals)[0]

    def encode_vdnoc(self, vdnoc: np.ndarray) -> tuple[np.ndarray, list[np.ndarray]]:
        c, skips = self._vdnoc(self._state, jnp.asarray(vdnoc, jnp.float32))
        return np.asarray(c), [np.asarray(s) for s in skips]

    def decode(
        self,
        f_i: np.ndarray,
        f_e: np.ndarray,
        c_e: np.ndarray,
        geometry_skips: Sequence[np.ndarray],
        vdnoc_skips: Sequence[np.ndarray],
    ) -> np.ndarray:
        return np.asarray(
            self._decode(self._state, f_i, f_e, c_e, list(geometry_skips), list(vdnoc_skips))
        )
