"""Levelling (robot.levelling) against analytic answers.

Every pose here is built from exact rotations, so the comparisons are float64 round-off on unit
vectors and metre-scale positions: a few ulp of 1 per matrix product, far below 1e-12.
"""

from __future__ import annotations

import numpy as np
import pytest

from render.objects.grasps import FINGER_PAD
from robot.levelling import MAX_TILT_DEG, levelled, tilt_from_vertical

ATOL = 1e-12


def rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """(3, 3) rotation by ``angle`` radians about ``axis`` (Rodrigues)."""
    k = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def table_plane(up: np.ndarray, point: np.ndarray) -> np.ndarray:
    """(4,) plane through ``point`` with unit normal ``up``."""
    up = up / np.linalg.norm(up)
    return np.append(up, -up @ point)


def level_grasp(up: np.ndarray, closing: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """(4, 4) a grasp approaching along -up with closing axis ``closing`` (on the table)."""
    T = np.eye(4)
    z = -up / np.linalg.norm(up)
    x = closing / np.linalg.norm(closing)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, origin
    return T


def tilted_about_tips(T: np.ndarray, axis: np.ndarray, angle: float) -> np.ndarray:
    """(4, 4) ``T`` turned by ``angle`` about ``axis`` through its fingertips' midpoint."""
    R = rotation(axis, angle)
    tips = T[:3, 3] + FINGER_PAD * T[:3, 2]
    out = T.copy()
    out[:3, :3] = R @ T[:3, :3]
    out[:3, 3] = tips - FINGER_PAD * out[:3, 2]
    return out


def tips_of(T: np.ndarray) -> np.ndarray:
    return T[:3, 3] + FINGER_PAD * T[:3, 2]


# A camera looking down at a table about 0.9 m away, the table tilted 20 degrees from facing it
# (its up normal points back towards the camera, but along no camera axis).
UP = rotation(np.array([1.0, 0.2, 0.0]), np.deg2rad(20)) @ np.array([0.0, 0.0, -1.0])
PLANE = table_plane(UP, np.array([0.02, 0.05, 0.93]))
CLOSING = np.cross(UP, np.array([0.3, 1.0, 0.1]))
ORIGIN = np.array([0.01, 0.04, 0.85])


def test_tilted_grasp_comes_back_vertical_with_same_tips_and_closing_projection() -> None:
    level = level_grasp(UP, CLOSING, ORIGIN)
    axis = np.array([0.4, -0.7, 0.2])  # any axis: the tilt mixes approach and closing
    tilted = tilted_about_tips(level, axis, np.deg2rad(12))
    assert np.rad2deg(tilt_from_vertical(tilted, PLANE)) > 5
    out = levelled(tilted, PLANE)
    np.testing.assert_allclose(out[:3, 2], -UP, atol=ATOL)
    np.testing.assert_allclose(tips_of(out), tips_of(tilted), atol=ATOL)
    projected = tilted[:3, 0] - (tilted[:3, 0] @ UP) * UP
    np.testing.assert_allclose(out[:3, 0], projected / np.linalg.norm(projected), atol=ATOL)
    np.testing.assert_allclose(out[:3, :3].T @ out[:3, :3], np.eye(3), atol=ATOL)
    assert np.linalg.det(out[:3, :3]) == pytest.approx(1.0, abs=ATOL)
    np.testing.assert_allclose(out[3], [0, 0, 0, 1], atol=0)


def test_tilt_about_the_closing_axis_is_undone_exactly() -> None:
    """Tilting about the closing axis leaves it on the table: levelling is the exact inverse."""
    level = level_grasp(UP, CLOSING, ORIGIN)
    tilted = tilted_about_tips(level, CLOSING, np.deg2rad(20))
    assert np.rad2deg(tilt_from_vertical(tilted, PLANE)) == pytest.approx(20, abs=1e-9)
    np.testing.assert_allclose(levelled(tilted, PLANE), level, atol=ATOL)


def test_level_grasp_is_a_fixed_point() -> None:
    level = level_grasp(UP, CLOSING, ORIGIN)
    np.testing.assert_allclose(levelled(level, PLANE), level, atol=ATOL)
    assert tilt_from_vertical(level, PLANE) == pytest.approx(0.0, abs=1e-6)


def test_grasp_beyond_the_threshold_is_unchanged() -> None:
    level = level_grasp(UP, CLOSING, ORIGIN)
    steep = tilted_about_tips(level, CLOSING, np.deg2rad(MAX_TILT_DEG + 5))
    side = tilted_about_tips(level, CLOSING, np.deg2rad(90))
    np.testing.assert_array_equal(levelled(steep, PLANE), steep)
    np.testing.assert_array_equal(levelled(side, PLANE), side)


def test_tilted_table_levels_to_its_normal_not_the_camera_axes() -> None:
    """On a table tilted 20 degrees in the camera frame the result approaches along that
    table's normal, and a grasp along the camera's own +z (the optical axis) is turned to it."""
    along_optical_axis = np.eye(4)
    along_optical_axis[:3, 3] = ORIGIN
    assert np.rad2deg(tilt_from_vertical(along_optical_axis, PLANE)) == pytest.approx(20, abs=1e-9)
    out = levelled(along_optical_axis, PLANE)
    np.testing.assert_allclose(out[:3, 2], -UP, atol=ATOL)
    assert abs(out[:3, 2] @ np.array([0.0, 0.0, 1.0])) < 1 - 1e-3
    np.testing.assert_allclose(tips_of(out), tips_of(along_optical_axis), atol=ATOL)


def test_plane_scale_does_not_matter_and_bad_input_is_refused() -> None:
    tilted = tilted_about_tips(level_grasp(UP, CLOSING, ORIGIN), CLOSING, np.deg2rad(8))
    np.testing.assert_allclose(levelled(tilted, 3.0 * PLANE), levelled(tilted, PLANE), atol=ATOL)
    with pytest.raises(ValueError, match="max_tilt_rad"):
        levelled(tilted, PLANE, max_tilt_rad=np.pi / 2)
    with pytest.raises(ValueError, match="normal"):
        levelled(tilted, np.array([0.0, 0.0, 0.0, 1.0]))


@pytest.mark.parametrize("tilt_deg", [10.0, MAX_TILT_DEG + 12.0])
def test_dgcm_levels_a_tilted_experience_and_keeps_a_steep_one(tilt_deg: float) -> None:
    """A can's top grasp stored tilted by ``tilt_deg`` about its closing axis, queried with the
    very view it was stored from: DGCM-Net's transfer returns it about as tilted (the raw
    cluster); the candidate approaches along the segmented table's normal when that tilt is
    within ``MAX_TILT_DEG`` (exactly: levelling sets it), and is the cluster's pose beyond."""
    from conftest import BUNDLED_MODEL

    from dgcmjax.experience.proposer import MemoryExperiences
    from dgcmjax.experience.record import group_from_image
    from dgcmjax.network.loading import load_model
    from render.objects import make_procedural
    from robot.experiments.prior_experience import annotated_view
    from robot.methods import DgcmMethod
    from robot.scene import Scene

    model = load_model(BUNDLED_MODEL)
    scene = Scene(make_procedural("can", 0, seed=0))
    view = annotated_view(scene, seed=3)
    scene.close()
    obs = view.observation
    plane = obs.segmentation.plane
    stored = tilted_about_tips(view.T_cam_grasp, view.T_cam_grasp[:3, 0], np.deg2rad(tilt_deg))
    store = MemoryExperiences()
    store.add_group(
        group_from_image(model, obs.depth, obs.segmentation.mask, obs.K, stored, view.width)
    )
    method = DgcmMethod(model, store)
    candidates = method.propose(obs, np.random.default_rng(0)).candidates
    raw = method.last.clusters[0].T_cam_grasp
    assert abs(np.rad2deg(tilt_from_vertical(raw, plane)) - tilt_deg) < 5  # transfer error
    best = candidates[0].T_cam_grasp
    if tilt_deg <= MAX_TILT_DEG:
        assert tilt_from_vertical(best, plane) < 1e-6
        np.testing.assert_allclose(tips_of(best), tips_of(raw), atol=ATOL)
    else:
        np.testing.assert_array_equal(best, raw)
