"""MuJoCo depth against an independent Open3D ray cast of the same mesh, pose and scale."""

import numpy as np
import pytest
from raycast import posed_vertices, raycast

from render.camera import HSR_HEAD, crop_window
from render.objects import make_procedural
from render.poses import PoseSampler, pose_from_view
from render.view_scene import ObjectViewRenderer


@pytest.fixture(scope="module")
def objects():
    return [make_procedural(name, 0, 0) for name in ("can", "mug", "clamp", "bowl")]


@pytest.mark.parametrize("object_index", range(4))
def test_crop_depth_matches_ray_cast(objects, object_index):
    obj = objects[object_index]
    views = ObjectViewRenderer(objects, 128)
    sampler = PoseSampler(HSR_HEAD)
    rng = np.random.default_rng(object_index)
    for _ in range(3):
        T = pose_from_view(sampler.view(rng, cylindrical=False), HSR_HEAD.K)
        scale = sampler.scales(rng, cylindrical=False)[0]
        K_crop = crop_window(T[:3, 3], HSR_HEAD.K, 0.3, 128).K_crop(HSR_HEAD.K)
        depth = views.depth(object_index, T, scale, K_crop)
        expected, _, _ = raycast(
            posed_vertices(obj.mesh.vertices, T, scale), obj.mesh.faces, K_crop, 128, 128
        )
        both = (depth > 0) & (expected > 0)
        assert ((depth > 0) == (expected > 0)).mean() >= 0.99
        assert both.sum() > 200
        assert np.median(np.abs(depth[both] - expected[both])) <= 1e-3
    views.close()


def test_full_frame_crop_equals_direct_crop_render(objects):
    """Rendering the window directly at S x S sees what the full frame sees at those rays."""
    K = HSR_HEAD.K
    T = np.eye(4)
    T[:3, 3] = (0.05, -0.02, 1.2)
    scale = np.array([1.1, 0.9, 1.3])
    full = ObjectViewRenderer(objects, HSR_HEAD.width, HSR_HEAD.height)
    crop = ObjectViewRenderer(objects, 128)
    window = crop_window(T[:3, 3], K, 0.3, 128)
    direct = crop.depth(0, T, scale, window.K_crop(K))
    from render.camera import resample_nearest

    resampled = resample_nearest(full.depth(0, T, scale, K), window)
    both = (direct > 0) & (resampled > 0)
    # Nearest resampling reads the full pixel containing each crop ray: within a pixel.
    assert ((direct > 0) == (resampled > 0)).mean() > 0.97
    assert np.median(np.abs(direct[both] - resampled[both])) < 2e-3
    full.close()
    crop.close()


def test_switching_objects_and_scales_renders_the_right_mesh(objects):
    """A renderer reused across objects and scales never shows stale geometry."""
    K = crop_window(np.array([0, 0, 1.3]), HSR_HEAD.K, 0.3, 96).K_crop(HSR_HEAD.K)
    views = ObjectViewRenderer(objects, 96)
    T = np.eye(4)
    T[2, 3] = 1.3
    for k, s in [(0, 1.0), (1, 1.2), (0, 1.4), (2, 0.9), (0, 1.0)]:
        scale = np.full(3, s)
        depth = views.depth(k, T, scale, K)
        expected, _, _ = raycast(
            posed_vertices(objects[k].mesh.vertices, T, scale), objects[k].mesh.faces, K, 96, 96
        )
        assert ((depth > 0) == (expected > 0)).mean() >= 0.99
    views.close()


def test_a_missing_opengl_back_end_names_the_fix():
    import os
    import subprocess
    import sys

    env = {**os.environ, "MUJOCO_GL": "no-such-backend"}
    result = subprocess.run(
        [sys.executable, "-c", "import render.view_scene"], env=env, capture_output=True, text=True
    )
    assert result.returncode != 0
    assert "RenderingUnavailableError" in result.stderr and "apt-get install" in result.stderr
