"""Export a trained run's weights and network config into one ``.npz`` (no JAX needed to read).

    python -m dgcmjax.commands.export_model --workdir runs/small --out model.npz [--step N] [--kernels float16]

Layout: ``format`` (int), ``model_config`` (JSON text of dgcmjax.network.config.ModelConfig), ``step``,
and one array per variable named ``params/<module path>`` or ``batch_stats/<module path>``
(``/``-joined attribute names, e.g. ``params/geometry/stem/kernel``; convolution kernels are
HWIO, dense kernels (in, out)). The numpy inference path reads exactly this.

Kernels (every parameter of two or more dimensions) are float32, or float16 with
``--kernels float16``, which halves the file and moves the outputs by the rounding (the bundled
model's descriptors, VD-NOC codes and decoded VD-NOC by 6e-5 to 4e-4 of their norm, on rendered
views); biases, batch-norm scales and statistics stay float32. Readers cast every array to
float32 (the numpy path) or to the network's own dtype (:func:`restore_arrays`).
"""

from __future__ import annotations

import io

import jax
import numpy as np
from flax import nnx

from dgcmjax.network.config import ModelConfig

FORMAT = 1
KERNEL_DTYPES = ("float32", "float16")


def array_name(prefix: str, path) -> str:
    """``prefix/<module path>`` of a pytree key path (``/``-joined attribute names and indices)."""
    return f"{prefix}/" + "/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path)


def flatten(tree, prefix: str) -> dict[str, np.ndarray]:
    """{name: array} of an nnx state, named by :func:`array_name`."""
    paths = jax.tree_util.tree_flatten_with_path(nnx.to_pure_dict(tree))[0]
    return {array_name(prefix, path): np.asarray(leaf) for path, leaf in paths}


def restore_arrays(tree, arrays: dict[str, np.ndarray], prefix: str) -> None:
    """Fill an nnx state ``tree`` in place from the arrays :func:`flatten` wrote (the inverse)."""
    pure = nnx.to_pure_dict(tree)
    paths, treedef = jax.tree_util.tree_flatten_with_path(pure)
    leaves = []
    for path, leaf in paths:
        name = array_name(prefix, path)
        if name not in arrays or arrays[name].shape != leaf.shape:
            found = arrays[name].shape if name in arrays else "nothing"
            raise ValueError(f"{name}: the network needs {leaf.shape}, the file has {found}")
        leaves.append(jax.numpy.asarray(arrays[name], dtype=leaf.dtype))
    nnx.replace_by_pure_dict(tree, jax.tree_util.tree_unflatten(treedef, leaves))


def store_kernels(params: dict[str, np.ndarray], dtype: str) -> dict[str, np.ndarray]:
    """``params`` with every array of two or more dimensions (the kernels) cast to ``dtype``."""
    if dtype not in KERNEL_DTYPES:
        raise ValueError(f"kernel dtype {dtype!r}: choose one of {KERNEL_DTYPES}")
    return {name: a.astype(dtype) if a.ndim >= 2 else a for name, a in params.items()}


def export_state(
    state: dict, model_config: ModelConfig, step: int, kernels: str = "float32"
) -> bytes:
    """The ``.npz`` bytes of a training state (``params``, ``batch_stats``), kernels in ``kernels``."""
    arrays = {
        "format": np.array(FORMAT),
        "model_config": np.array(model_config.to_json()),
        "step": np.array(step),
        **store_kernels(flatten(state["params"], "params"), kernels),
        **flatten(state["batch_stats"], "batch_stats"),
    }
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()
