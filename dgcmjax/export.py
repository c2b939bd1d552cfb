"""Export a trained run's weights and network config into one ``.npz`` (no JAX needed to read).

    python -m dgcmjax.export --workdir runs/small --out model.npz [--step N]

Layout: ``format`` (int), ``model_config`` (JSON text of dgcmjax.model_config.ModelConfig), ``step``,
and one array per variable named ``params/<module path>`` or ``batch_stats/<module path>``
(``/``-joined attribute names, e.g. ``params/geometry/stem/kernel``; convolution kernels are
HWIO, dense kernels (in, out)). The numpy inference path reads exactly this.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
from pathlib import Path

import jax
import numpy as np
import orbax.checkpoint as ocp
from flax import nnx

from dgcmjax import training
from dgcmjax.model_config import ModelConfig

FORMAT = 1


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
        leaves.append(jax.numpy.asarray(arrays[name]))
    nnx.replace_by_pure_dict(tree, jax.tree_util.tree_unflatten(treedef, leaves))


def export_state(state: dict, model_config: ModelConfig, step: int) -> bytes:
    arrays = {
        "format": np.array(FORMAT),
        "model_config": np.array(model_config.to_json()),
        "step": np.array(step),
        **flatten(state["params"], "params"),
        **flatten(state["batch_stats"], "batch_stats"),
    }
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def export(workdir: str | Path, out: str | Path, step: int | None = None) -> Path:
    """Write ``out`` from the run in ``workdir`` (its latest checkpoint unless ``step``)."""
    from render.manifest import atomic_write_bytes

    workdir = Path(workdir).resolve()
    config_path = workdir / "config.json"
    if not config_path.is_file():
        raise SystemExit(f"{workdir} is not a training run (no config.json)")
    import ml_collections

    config = ml_collections.ConfigDict(json.loads(config_path.read_text()))
    _, _, state, _ = training.build(config, init_weights=False)
    with ocp.CheckpointManager(workdir / "checkpoints") as manager:
        step = manager.latest_step() if step is None else step
        if step is None:
            raise SystemExit(f"{workdir} has no checkpoint yet")
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, state)
        state = manager.restore(step, args=ocp.args.StandardRestore(abstract))
    data = export_state(state, training.model_config(config), int(step))
    atomic_write_bytes(Path(out), data)
    return Path(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m dgcmjax.export",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--workdir", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--step", type=int, default=None)
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    path = export(args.workdir, args.out, args.step)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
