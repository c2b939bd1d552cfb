"""The numpy inference path against the Flax model, and with JAX absent."""

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from conftest import BUNDLED_MODEL as BUNDLED
from flax import nnx

from dgcmjax.network import model_file
from dgcmjax.network.config import ModelConfig
from dgcmjax.network.flax_model import DGCMNet
from dgcmjax.network.loading import load_model
from dgcmjax.network.numpy_model import ModelFileError, NumpyDGCMNet

REPO = Path(__file__).resolve().parents[1]
# Max abs difference between the backends, relative to the largest magnitude of the array
# compared. Both compute in float32 with BLAS and XLA summing in different orders (which also
# differ between CPUs): each layer's dot products of n <= 3 * 3 * 256 terms round to about
# sqrt(n) * 6e-8 = 3e-6 of their scale, compounding over the ~20 layers to an output; measured
# 2e-7 to 1e-6 (bundled model, rendered views). Relative, because an absolute bound is scale
# dependent: the bundled model's deepest geometry skips reach 32, where 1e-4 absolute was only
# 5x their measured rounding difference (1.9e-5).
TOLERANCE = 1e-4


def assert_close(got: np.ndarray, want: np.ndarray) -> None:
    """``got`` equals ``want`` to :data:`TOLERANCE` of ``want``'s largest magnitude."""
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, atol=TOLERANCE * float(np.abs(want).max()), rtol=0)


def random_model_file(
    tmp_path: Path, cfg: ModelConfig, seed: int = 0, kernels: str = "float32"
) -> Path:
    """Export a randomly initialised network, with non-trivial batch-norm statistics."""
    model = DGCMNet(cfg, rngs=nnx.Rngs(seed))
    _, params, stats = nnx.split(model, nnx.Param, nnx.BatchStat)
    rng = np.random.default_rng(seed)
    pure = nnx.to_pure_dict(stats)
    for bn in model_file.flatten(stats, "batch_stats"):
        parts = bn.split("/")[1:]
        node = pure
        for key in parts[:-1]:
            node = node[int(key) if key.isdigit() else key]
        shape = node[parts[-1]].shape
        node[parts[-1]] = (
            rng.uniform(0.5, 2.0, shape) if parts[-1] == "var" else rng.normal(0, 0.3, shape)
        ).astype(np.float32)
    nnx.replace_by_pure_dict(stats, pure)
    path = tmp_path / f"model-{kernels}.npz"
    state = {"params": params, "batch_stats": stats}
    path.write_bytes(model_file.export_state(state, cfg, 7, kernels))
    return path


def assert_backends_agree(path: Path, normals: np.ndarray, vdnoc: np.ndarray) -> None:
    ref, fast = load_model(path, "jax"), load_model(path, "numpy")
    f_j, g_j = ref.encode_geometry(normals)
    f_n, g_n = fast.encode_geometry(normals)
    c_j, v_j = ref.encode_vdnoc(vdnoc)
    c_n, v_n = fast.encode_vdnoc(vdnoc)
    for a, b in [(f_j, f_n), (c_j, c_n), *zip(g_j, g_n, strict=True), *zip(v_j, v_n, strict=True)]:
        assert_close(b, a)
    # One input against every experience (broadcast skips), as retrieval decodes.
    one = [s[:1] for s in g_j]
    assert_close(
        fast.decode(f_n[:1], f_n, c_n, [s[:1] for s in g_n], v_n),
        ref.decode(f_j[:1], f_j, c_j, one, v_j),
    )
    # And against the training model's own forward pass.
    model = DGCMNet(ref.config, rngs=nnx.Rngs(1))
    graphdef, params, stats = nnx.split(model, nnx.Param, nnx.BatchStat)
    with np.load(path) as z:
        arrays = dict(z)
    model_file.restore_arrays(params, arrays, "params")
    model_file.restore_arrays(stats, arrays, "batch_stats")
    model = nnx.merge(graphdef, params, stats)
    model.eval()
    _, _, v = model(normals, normals[::-1], vdnoc)
    f_e, g_e = fast.encode_geometry(normals[::-1])
    del g_e
    assert_close(fast.decode(f_n, f_e, c_n, g_n, v_n), np.asarray(v))


def test_numpy_matches_flax_on_random_weights_and_inputs(tmp_path):
    cfg = ModelConfig(crop_size=64, width=0.125, resnet_blocks=(2, 1))
    path = random_model_file(tmp_path, cfg)
    rng = np.random.default_rng(0)
    normals = rng.normal(size=(3, 64, 64, 3)).astype(np.float32)
    vdnoc = rng.uniform(-1, 1, (3, 64, 64, 3)).astype(np.float32)
    assert_backends_agree(path, normals, vdnoc)


def rendered_crops(size: int, count: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Normals and VD-NOC crops (count, size, size, 3) of rendered full-image views."""
    from render.camera import HSR_HEAD
    from render.objects import make_procedural
    from render.poses import PoseSampler, pose_from_view
    from render.preprocess import preprocess
    from render.view_scene import ObjectViewRenderer

    objects = [make_procedural(name, 0, seed=3) for name in ("mug", "bottle")]
    renderer = ObjectViewRenderer(objects, HSR_HEAD.width, HSR_HEAD.height)
    sampler, rng = PoseSampler(HSR_HEAD), np.random.default_rng(0)
    normals, vdnoc = [], []
    for k in range(count):
        T = pose_from_view(sampler.view(rng, cylindrical=False), HSR_HEAD.K)
        depth = renderer.depth(k % 2, T, sampler.scales(rng, False)[0], HSR_HEAD.K)
        crop = preprocess(depth, depth > 0, HSR_HEAD.K, size=size)
        normals.append(crop.normals)
        vdnoc.append(crop.vdnoc)
    renderer.close()
    return np.stack(normals), np.stack(vdnoc).astype(np.float32)


def test_float16_kernels_halve_the_file_and_move_outputs_by_their_rounding(tmp_path):
    cfg = ModelConfig(crop_size=64, width=0.125, resnet_blocks=(2, 1))
    full = random_model_file(tmp_path, cfg)
    half = random_model_file(tmp_path, cfg, kernels="float16")
    with np.load(half) as z:
        for name in z.files:
            expected = np.float16 if name.startswith("params/") and z[name].ndim >= 2 else None
            assert (z[name].dtype == np.float16) == (expected is not None), name
    assert half.stat().st_size < 0.6 * full.stat().st_size
    normals, vdnoc = rendered_crops(64)
    # Both backends read the same rounded kernels, so they agree as closely as on float32 files.
    assert_backends_agree(half, normals, vdnoc)
    exact, rounded = load_model(full), load_model(half)
    f, skips = exact.encode_geometry(normals)
    c, v_skips = exact.encode_vdnoc(vdnoc)
    f_h, skips_h = rounded.encode_geometry(normals)
    c_h, v_skips_h = rounded.encode_vdnoc(vdnoc)
    v = exact.decode(f, f[::-1], c, skips, v_skips)
    v_h = rounded.decode(f_h, f_h[::-1], c_h, skips_h, v_skips_h)
    # float16 keeps 11 significant bits (relative rounding 2^-11 = 4.9e-4 a weight).
    for a, b in [(f, f_h), (c, c_h), (v, v_h)]:
        relative = np.linalg.norm(b - a) / np.linalg.norm(a)
        assert 1e-5 < relative < 1e-2


def test_numpy_matches_flax_for_the_bundled_model_on_rendered_views():
    normals, vdnoc = rendered_crops(NumpyDGCMNet(BUNDLED).config.crop_size)
    assert_backends_agree(BUNDLED, normals, vdnoc)


def test_numpy_path_runs_with_jax_unimportable():
    script = textwrap.dedent(
        f"""
        import sys
        for name in ("jax", "jaxlib", "flax", "optax", "orbax"):
            sys.modules[name] = None  # any import of these now raises ImportError
        import numpy as np
        from dgcmjax.network.loading import load_model
        net = load_model({str(BUNDLED)!r})
        S = net.config.crop_size
        x = np.random.default_rng(0).normal(size=(2, S, S, 3)).astype(np.float32)
        f, skips = net.encode_geometry(x)
        c, vskips = net.encode_vdnoc(np.tanh(x))
        v = net.decode(f[:1], f, c, [s[:1] for s in skips], vskips)
        assert f.shape == (2, 256) and v.shape == (2, S, S, 3) and np.isfinite(v).all()
        loaded = [m for m in sys.modules if m.split(".")[0] in ("jax", "flax") and sys.modules[m]]
        assert not loaded, loaded
        print("ok", type(net).__module__)
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, check=False
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["ok", "dgcmjax.network.numpy_model"]


def test_model_file_errors_name_the_fix(tmp_path):
    with pytest.raises(ModelFileError, match="does not exist"):
        NumpyDGCMNet(tmp_path / "absent.npz")
    broken = tmp_path / "broken.npz"
    broken.write_bytes(BUNDLED.read_bytes()[:1000])
    with pytest.raises(ModelFileError, match="dgcmjax.commands.export_model"):
        NumpyDGCMNet(broken)
    other = tmp_path / "other.npz"
    np.savez(other, weights=np.zeros(3))
    with pytest.raises(ModelFileError, match="not a dgcmjax model"):
        NumpyDGCMNet(other)
    with pytest.raises(ValueError, match="unknown inference backend"):
        load_model(BUNDLED, "torch")
    net = NumpyDGCMNet(BUNDLED)
    with pytest.raises(ValueError, match=r"\(B, 64, 64, 3\)"):
        net.encode(np.zeros((1, 128, 128, 3), np.float32))


@pytest.mark.parametrize(
    "cfg",
    [
        ModelConfig(crop_size=64, width=0.125, resnet_blocks=(2, 1)),
        ModelConfig(crop_size=64, width=0.5, resnet_blocks=(2, 2)),  # the bundled model's
        ModelConfig(),  # the paper's
        ModelConfig(crop_size=96, width=0.25, resnet_blocks=(1, 3), descriptor_dim=64),
    ],
    ids=["tiny", "small", "paper", "odd"],
)
def test_the_model_file_shape_table_is_the_flax_networks(cfg):
    """numpy_model.variable_shapes (what model files are checked against, without JAX) lists
    exactly the Flax network's arrays, by their exported names, with their shapes."""
    import jax

    from dgcmjax.network.numpy_model import variable_shapes

    model = nnx.eval_shape(lambda: DGCMNet(cfg, rngs=nnx.Rngs(0)))
    _, params, stats = nnx.split(model, nnx.Param, nnx.BatchStat)
    flax_shapes = {}
    for prefix, tree in (("params", params), ("batch_stats", stats)):
        for path, leaf in jax.tree_util.tree_flatten_with_path(nnx.to_pure_dict(tree))[0]:
            flax_shapes[model_file.array_name(prefix, path)] = tuple(leaf.shape)
    assert variable_shapes(cfg) == flax_shapes


def _rewritten(tmp_path: Path, change) -> Path:
    """A copy of the bundled model file with ``change(arrays)`` applied to its entries."""
    with np.load(BUNDLED) as z:
        arrays = {name: z[name] for name in z.files}
    change(arrays)
    path = tmp_path / "changed.npz"
    np.savez(path, **arrays)
    return path


def _set(name, value):
    return lambda arrays: arrays.__setitem__(name, value)


def _config_with(**fields):
    def change(arrays):
        config = json.loads(str(arrays["model_config"]))
        config.update(fields)
        arrays["model_config"] = np.array(json.dumps(config))

    return change


KERNEL = "params/geometry/head/1/kernel"
BROKEN_MODEL_FILES = {
    "wrong kernel shape": (
        lambda a: a.__setitem__(KERNEL, np.ascontiguousarray(a[KERNEL][:, :, :, :-1])),
        f"array {KERNEL} has shape \\(3, 3, 128, 127\\).*makes it \\(3, 3, 128, 128\\)",
    ),
    "model_config not JSON": (
        _set("model_config", np.array('{"crop_size": 64,')),
        "not valid JSON",
    ),
    "model_config a list": (_set("model_config", np.array("[64]")), "must be a JSON object"),
    "crop_size not a multiple of 32": (_config_with(crop_size=50), "crop_size must be a multiple"),
    "crop_size a string": (_config_with(crop_size="64"), "crop_size must be a positive integer"),
    "negative width": (_config_with(width=-0.5), "width must be a positive"),
    "one resnet stage": (_config_with(resnet_blocks=[2]), "resnet_blocks must be 2 positive"),
    "config of another network": (
        _config_with(width=0.25),
        "does not hold the arrays of its model_config|has shape",
    ),
    "missing array": (lambda a: a.pop("params/decoder/out/bias"), "missing \\['params/decoder/out"),
    "extra array": (_set("params/decoder/extra/kernel", np.zeros(3)), "unexpected"),
    "NaN weight": (
        lambda a: a.__setitem__(KERNEL, np.full_like(a[KERNEL], np.nan)),
        f"array {KERNEL} holds NaN",
    ),
    "format a string": (_set("format", np.array("1")), "format must be one integer"),
}


@pytest.mark.parametrize("case", list(BROKEN_MODEL_FILES))
def test_broken_model_files_are_refused_on_open_naming_the_array_or_field(tmp_path, case):
    """A model file whose arrays do not fit its config, or whose config is broken, is a
    ModelFileError on opening, for both backends, naming what is wrong, instead
    of a broadcast ValueError or a JSONDecodeError later."""
    change, message = BROKEN_MODEL_FILES[case]
    path = _rewritten(tmp_path, change)
    for backend in ("numpy", "jax"):
        with pytest.raises(ModelFileError, match=message) as e:
            load_model(path, backend)
        assert str(path) in str(e.value) and "python -m dgcmjax.commands.export_model" in str(
            e.value
        )


def test_the_propose_command_reports_a_broken_model_file_in_one_line(tmp_path, capsys):
    from dgcmjax.commands import propose

    path = _rewritten(tmp_path, BROKEN_MODEL_FILES["wrong kernel shape"][0])
    np.save(tmp_path / "d.npy", np.ones((8, 8), np.float32))
    args = ["--model", str(path), "--db", str(tmp_path), "--intrinsics", "500,500,4,4"]
    args += ["--depth", str(tmp_path / "d.npy"), "--mask", str(tmp_path / "d.npy")]
    assert propose.main([*args, "--json", str(tmp_path / "o.json")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and KERNEL in err and "Traceback" not in err
