"""View poses against scipy's rotations and the pinhole projection they must agree with."""

import numpy as np
from scipy.spatial.transform import Rotation

from render.camera import HSR_HEAD, project
from render.poses import R_CAM_CANONICAL, ViewParams, axis_rotation, pose_from_view


def test_axis_rotations_are_scipys_floats_exactly():
    angles = np.random.default_rng(0).uniform(-np.pi, np.pi, 2000)
    for axis, name in enumerate("xyz"):
        for a in angles:
            np.testing.assert_array_equal(
                axis_rotation(axis, a), Rotation.from_euler(name, a).as_matrix()
            )


def test_pose_puts_the_object_on_its_pixel_at_its_distance_and_turns_it_as_described():
    K = HSR_HEAD.K
    view = ViewParams(azimuth=0.4, elevation=0.3, roll=-0.2, distance=1.3, pixel=(201.5, 333.25))
    T = pose_from_view(view, K)
    np.testing.assert_allclose(project(T[:3, 3], K), view.pixel, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(T[:3, 3]), view.distance, rtol=1e-12)
    R = (
        Rotation.from_euler("z", view.roll).as_matrix()
        @ Rotation.from_euler("x", view.elevation).as_matrix()
        @ R_CAM_CANONICAL
        @ Rotation.from_euler("z", view.azimuth).as_matrix()
    )
    np.testing.assert_array_equal(T[:3, :3], R)
    np.testing.assert_array_equal(T[3], [0, 0, 0, 1])
