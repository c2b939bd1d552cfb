"""Pair labels and the VD-NOC target V_{i;e} against an independent ray-cast computation."""

import numpy as np
import pytest
from raycast import posed_vertices, raycast

from render.camera import HSR_HEAD, crop_window
from render.objects import make_procedural
from render.pairs import is_positive_pair, target_vdnoc, visible_overlap
from render.poses import R_CAM_CANONICAL
from render.preprocess import finish_crop, to_vdnoc, vdnoc_normalisation
from render.synth import posed_surface, visible_points
from render.view_scene import ObjectViewRenderer

K = HSR_HEAD.K


@pytest.fixture(scope="module")
def mug():
    return make_procedural("mug", 0, 0)


def view(obj, views, T, scale):
    window = crop_window(T[:3, 3], K, 0.3, 128)
    depth = views.depth(0, T, scale, window.K_crop(K))
    crop = finish_crop(window, K, depth, depth > 0)
    surface = (obj.surface_points.astype(float), obj.surface_normals.astype(float))
    points, normals = posed_surface(surface, T, scale)
    return crop, visible_points(points, normals, crop, 0.005)


def pose(azimuth_deg: float, elevation_deg: float = 30.0) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = (
        Rotation.from_euler("x", elevation_deg, degrees=True).as_matrix()
        @ R_CAM_CANONICAL
        @ Rotation.from_euler("z", azimuth_deg, degrees=True).as_matrix()
    )
    T[:3, 3] = (0.03, -0.02, 1.25)
    return T


def test_target_of_one_pose_at_two_scales_matches_ray_casting(mug):
    views = ObjectViewRenderer([mug], 128)
    T = pose(20.0)
    s_i, s_e = np.array([0.9, 0.9, 1.2]), np.array([1.4, 1.4, 0.85])
    crop_i, _ = view(mug, views, T, s_i)
    crop_e, _ = view(mug, views, T, s_e)
    m = crop_i.mask
    obj_coords_i = np.zeros_like(crop_i.points)
    obj_coords_i[m] = ((crop_i.points[m] - T[:3, 3]) @ T[:3, :3]) / s_i
    ours = target_vdnoc(obj_coords_i, m, T, s_e, crop_e.vdnoc_center, crop_e.vdnoc_extent)

    # Independent: cast i's rays at the mesh scaled by s_i, carry each hit's barycentric point to
    # the mesh scaled by s_e, normalise with e's own ray-cast points.
    depth_i, tri, uv = raycast(
        posed_vertices(mug.mesh.vertices, T, s_i), mug.mesh.faces, crop_i.K_crop, 128, 128
    )
    K_e = crop_e.K_crop
    depth_e, _, _ = raycast(
        posed_vertices(mug.mesh.vertices, T, s_e), mug.mesh.faces, K_e, 128, 128
    )
    rows, cols = np.nonzero(depth_e > 0)
    pts_e = (
        np.stack(
            [
                (cols + 0.5 - K_e[0, 2]) / K_e[0, 0],
                (rows + 0.5 - K_e[1, 2]) / K_e[1, 1],
                np.ones(len(rows)),
            ],
            -1,
        )
        * depth_e[rows, cols][:, None]
    )
    center_e, extent_e = vdnoc_normalisation(pts_e)
    hit = (depth_i > 0) & m
    corners = mug.mesh.vertices[mug.mesh.faces[tri[hit]]]  # (n, 3, 3) canonical
    u, v = uv[hit][:, :1], uv[hit][:, 1:]
    canonical = (1 - u - v) * corners[:, 0] + u * corners[:, 1] + v * corners[:, 2]
    X_e = (canonical * s_e) @ T[:3, :3].T + T[:3, 3]
    direct = to_vdnoc(X_e, center_e, extent_e)
    error = np.abs(ours[hit] - direct)
    assert hit.sum() > 1000
    assert np.median(error) < 0.01 and np.percentile(error, 95) < 0.03
    # The target is not i's own VD-NOC: the scale change moved the points.
    assert np.median(np.abs(ours[m] - crop_i.vdnoc[m])) > 0.05
    views.close()


def test_same_view_overlaps_fully_and_opposite_sides_not_at_all(mug):
    views = ObjectViewRenderer([mug], 128)
    s = np.ones(3)
    _, front = view(mug, views, pose(0.0, 0.0), s)
    _, again = view(mug, views, pose(0.0, 0.0), s)
    _, near = view(mug, views, pose(15.0, 0.0), s)
    _, back = view(mug, views, pose(180.0, 0.0), s)
    bits = {
        k: np.packbits(v) for k, v in dict(front=front, again=again, near=near, back=back).items()
    }
    assert visible_overlap(bits["front"], bits["again"]) == 1.0
    assert visible_overlap(bits["front"], bits["near"]) > 0.6
    assert visible_overlap(bits["front"], bits["back"]) < 0.1
    a = {"object_index": 0, "visible": bits["front"]}
    assert is_positive_pair(a, {"object_index": 0, "visible": bits["near"]})
    assert not is_positive_pair(a, {"object_index": 0, "visible": bits["back"]})
    assert not is_positive_pair(a, {"object_index": 1, "visible": bits["front"]})
    views.close()


def test_overlap_counts_area_not_vertices_near_dense_features(mug):
    """Visible surface samples are spread evenly: a view's count is proportional to its area."""
    views = ObjectViewRenderer([mug], 128)
    _, small = view(mug, views, pose(0.0), np.full(3, 0.8))
    _, large = view(mug, views, pose(0.0), np.full(3, 1.2))
    # The same samples are seen at both scales (uniform scaling changes no visibility).
    assert visible_overlap(np.packbits(small), np.packbits(large)) > 0.9
    views.close()
