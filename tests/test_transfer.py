"""Grasp transfer with an oracle decoder, rotated duplicates, clustering and fusion."""

import dataclasses

import numpy as np
import pytest
from conftest import BUNDLED_MODEL as BUNDLED
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from dgcmjax.experience.clustering import (
    aligned_rotation,
    cluster_grasps,
    fuse_scores,
    grasp_distance,
    grasp_error,
    grasp_is_correct,
    mean_pose,
)
from dgcmjax.experience.icp import PointTree
from dgcmjax.experience.record import (
    ROTATIONS_DEG,
    build_group,
    mirror_across,
    reimaged_depth,
    roll_about,
)
from dgcmjax.experience.transfer import (
    DEFAULT_SETTINGS,
    GraspProposal,
    kabsch,
    opening_width,
    roi_mask,
    roi_weights,
    surface_agreement,
    transfer_grasp,
    trimmed_kabsch,
    view_points,
)
from dgcmjax.network.loading import load_model
from render.camera import HSR_HEAD
from render.objects import GRASP_MARGIN, grasps_at_scale, make_procedural
from render.poses import ViewParams, pose_from_view
from render.preprocess import preprocess, to_vdnoc
from render.view_scene import ObjectViewRenderer

K = HSR_HEAD.K


def pose(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def two_views(obj, grasp, views) -> list[tuple]:
    """(T_cam_obj, scale, 64 px crop, T_cam_grasp, width) of ``obj`` rendered in each
    (ViewParams, (3,) scale) of ``views``, with ``grasp`` at that scale."""
    renderer = ObjectViewRenderer([obj], HSR_HEAD.width, HSR_HEAD.height)
    out = []
    for view, scale in views:
        T = pose_from_view(view, K)
        depth = renderer.depth(0, T, scale, K)
        crop = preprocess(depth, depth > 0, K, size=64)
        scaled = grasps_at_scale([grasp], scale)[0]
        out.append((T, scale, crop, T @ scaled.T_obj_grasp, scaled.width))
    renderer.close()
    return out


@pytest.fixture(scope="module")
def mug_views():
    """A mug (not symmetric: it has a handle) seen in two poses at two scales, its top grasp."""
    mug = make_procedural("mug", 0, seed=3)
    top = next(g for g in mug.grasps if g.kind == "top")
    return two_views(
        mug,
        top,
        [
            (ViewParams(0.3, 0.5, 0.1, 1.2, (300, 250)), np.ones(3)),
            (ViewParams(1.1, 0.3, -0.2, 1.4, (350, 220)), np.array([1.1, 1.1, 1.05])),
        ],
    )


def oracle_vdnoc(input_view, experience) -> np.ndarray:
    """The true V_{i;e}: each input pixel's canonical coordinate, posed as in the experience's
    (possibly rolled) view and normalised by its eq. 1."""
    T_i, scale_i, crop_i, _, _ = input_view
    T_e, scale_e, roll = experience
    u = (crop_i.points[crop_i.mask] - T_i[:3, 3]) @ T_i[:3, :3] / scale_i
    x_e = (u * scale_e) @ (roll @ T_e[:3, :3]).T + roll @ T_e[:3, 3]
    return x_e


def test_oracle_transfer_recovers_the_grasp_under_new_pose_and_scale(mug_views):
    model = load_model(BUNDLED)
    T_e, scale_e, crop_e, grasp_e, width_e = mug_views[0]
    _, _, crop_i, grasp_i, _ = input_view = mug_views[1]
    rows = build_group(model, crop_e, grasp_e, width_e)
    assert [r.rotation_deg for r in rows] == list(ROTATIONS_DEG)
    for k, e in enumerate(rows):  # the view and every rotated duplicate
        e.id = k
        roll = e.T_cam_grasp[:3, :3] @ grasp_e[:3, :3].T
        v = np.zeros_like(crop_i.points)
        v[crop_i.mask] = to_vdnoc(
            oracle_vdnoc(input_view, (T_e, scale_e, roll)), e.vdnoc_center, e.vdnoc_extent
        )
        exact = dataclasses.replace(DEFAULT_SETTINGS, object_icp=False)
        proposal = transfer_grasp(crop_i.points, crop_i.mask, v, e, 0.5, exact)
        assert isinstance(proposal, GraspProposal), proposal
        dt, dr = grasp_distance(proposal.T_cam_grasp, grasp_i)
        assert dt < 0.005 and dr < 2.0, (e.rotation_deg, dt, dr)
        assert proposal.score == pytest.approx(np.exp(-0.5) * proposal.agreement)
        assert 0.3 < proposal.agreement <= 1.0
        # ICP of the whole object trusts the shape over the correspondences: across a 10 %
        # scale change and views 46 degrees apart it turns exact ones by about 12 degrees in
        # all, 2-2.5 of them off the approach, within the offline metric (correspondences from
        # the network are far looser).
        refined = transfer_grasp(crop_i.points, crop_i.mask, v, e, 0.5)
        assert grasp_is_correct(refined.T_cam_grasp, grasp_i), e.rotation_deg
        assert proposal.roi_input.sum() >= e.roi.sum() // 2


def test_a_ring_wall_pinch_transfers_as_a_pinch():
    """A tape roll's wall pinch (2.2 cm across a 1 cm wall; the hole is 5.6 cm wide) carried onto
    a new pose and scale keeps its opening: the fingers fit into the hole. The rule before counted
    every point within the gripper's full opening, the far wall too, and found it too wide."""
    tape = make_procedural("tape", 14, seed=0)
    pinch = next(g for g in tape.grasps if g.kind == "top" and g.width < 0.05)
    views = two_views(
        tape,
        pinch,
        [
            (ViewParams(0.9, 0.2, 0.1, 1.1, (300, 250)), np.ones(3)),
            (ViewParams(0.8, 1.2, -0.2, 1.2, (340, 230)), np.full(3, 1.05)),
        ],
    )
    T_e, scale_e, crop_e, grasp_e, width_e = views[0]
    _, _, crop_i, grasp_i, width_i = views[1]
    e = build_group(load_model(BUNDLED), crop_e, grasp_e, width_e, rotations_deg=(0.0,))[0]
    e.id = 0
    v = np.zeros_like(crop_i.points)
    v[crop_i.mask] = to_vdnoc(
        oracle_vdnoc(views[1], (T_e, scale_e, np.eye(3))), e.vdnoc_center, e.vdnoc_extent
    )
    proposal = transfer_grasp(crop_i.points, crop_i.mask, v, e, distance=0.5)
    assert isinstance(proposal, GraspProposal), proposal
    dt, dr = grasp_distance(proposal.T_cam_grasp, grasp_i)
    assert dt < 0.005 and dr < 3.0, (dt, dr)
    assert width_e <= proposal.width <= max(width_e, width_i) + GRASP_MARGIN, proposal.width


def test_rotated_duplicates_show_the_same_surface_rolled(mug_views):
    _, _, crop, grasp, width = mug_views[0]
    points = view_points(crop.depth, crop.mask, crop.K_crop)
    S = crop.mask.shape[0]
    axis = np.linalg.solve(crop.K_crop, [S / 2, S / 2, 1.0])
    tree = cKDTree(points)
    for angle in (-90.0, 45.0):
        R = roll_about(axis, np.deg2rad(angle))
        depth, mask = reimaged_depth(crop.depth, crop.mask, crop.K_crop, R)
        assert abs(mask.sum() - crop.mask.sum()) < 0.1 * crop.mask.sum()
        rolled = view_points(depth, mask, crop.K_crop)
        # Rolled back, every point lies on the original view's surface (within a pixel's size).
        gap, _ = tree.query(rolled @ R)
        assert np.median(gap) < 0.002 and np.percentile(gap, 95) < 0.006
        # The ROI is where the rolled grasp's closing region meets the rolled surface.
        T = grasp.copy()
        T[:3, :] = R @ grasp[:3, :]
        points_img = np.zeros((S, S, 3))
        points_img[mask] = rolled
        roi = roi_mask(points_img, mask, T, width)
        assert (
            abs(roi.sum() - roi_mask(crop.points, crop.mask, grasp, width).sum()) <= 0.2 * roi.sum()
        )


def test_a_mirrored_group_is_the_mug_seen_at_its_mirrored_pose():
    """A mug is symmetric in its handle's plane (object y -> -y), so its view reflected in a plane
    through the camera centre is a render of the mug at pose M T S: the mirrored row's points lie
    on that render's surface and its grasp is that render's handle grasp."""
    mug = make_procedural("mug", 0, seed=3)
    handle = next(g for g in mug.grasps if g.kind == "handle")
    T = pose_from_view(ViewParams(0.9, 0.5, 0.1, 1.0, (330, 230)), K)
    renderer = ObjectViewRenderer([mug], HSR_HEAD.width, HSR_HEAD.height)
    depth = renderer.depth(0, T, np.ones(3), K)
    crop = preprocess(depth, depth > 0, K, size=64)
    axis = np.linalg.solve(crop.K_crop, [32.0, 32.0, 1.0])
    M = np.eye(4)
    M[:3, :3] = mirror_across(axis)
    T_mirrored = M @ T @ np.diag([1.0, -1.0, 1.0, 1.0])  # a proper rigid motion: det +1
    depth_m = renderer.depth(0, T_mirrored, np.ones(3), K)
    renderer.close()
    rendered = preprocess(depth_m, depth_m > 0, K, size=64)
    grasp = T @ handle.T_obj_grasp
    row = build_group(
        load_model(BUNDLED), crop, grasp, handle.width, rotations_deg=(0.0,), mirror=True
    )[0]
    assert row.depth is None  # the full image shows the view unmirrored
    points = view_points(row.depth_crop, row.mask, row.K_crop)
    truth = view_points(rendered.depth, rendered.mask, rendered.K_crop)
    for a, b in ((points, truth), (truth, points)):
        gap, _ = cKDTree(b).query(a)
        assert np.median(gap) < 0.002 and np.percentile(gap, 95) < 0.006
    assert abs(row.mask.sum() - crop.mask.sum()) < 0.1 * crop.mask.sum()
    R = row.T_cam_grasp[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    # Equal up to the finger swap, compared as matrices: float64 rounding is ~1e-15 here, and an
    # angle from arccos near 1 would turn it into ~1e-6 degrees (sqrt of the rounding).
    truth = T_mirrored @ handle.T_obj_grasp
    np.testing.assert_allclose(row.T_cam_grasp[:3, 3], truth[:3, 3], atol=1e-9)
    np.testing.assert_allclose(aligned_rotation(R, truth[:3, :3]), truth[:3, :3], atol=1e-9)
    assert row.roi.sum() >= 0.8 * roi_mask(crop.points, crop.mask, grasp, handle.width).sum()


def test_kabsch_and_its_trimmed_form_recover_a_rotation():
    rng = np.random.default_rng(0)
    R = Rotation.random(random_state=1).as_matrix()
    source = rng.normal(size=(200, 3))
    target = source @ R.T + [0.3, -1.0, 2.0]
    np.testing.assert_allclose(kabsch(source, target), R, atol=1e-10)
    noisy = target.copy()
    noisy[:30] += rng.normal(scale=2.0, size=(30, 3))  # 15 % gross outliers
    assert grasp_distance(pose(kabsch(source, noisy), 0), pose(R, 0))[1] > 1.0
    R_trim = trimmed_kabsch(source, noisy, trim=0.2)
    assert grasp_distance(pose(R_trim, 0), pose(R, 0))[1] < 0.01


def test_weighted_kabsch_is_kabsch_on_pairs_repeated_by_their_weights():
    rng = np.random.default_rng(2)
    source = rng.normal(size=(40, 3))
    target = source @ Rotation.random(random_state=3).as_matrix().T + rng.normal(0, 0.3, (40, 3))
    weights = rng.integers(1, 5, size=40)
    repeated = np.repeat(np.arange(40), weights)
    np.testing.assert_allclose(
        kabsch(source, target, weights), kabsch(source[repeated], target[repeated]), atol=1e-10
    )
    np.testing.assert_allclose(
        trimmed_kabsch(source, target, 0.0, weights=np.ones(40)), kabsch(source, target), atol=1e-12
    )


def test_surface_agreement_counts_the_points_laid_within_the_distance():
    u, v = np.meshgrid(np.linspace(0, 0.1, 11), np.linspace(0, 0.1, 11))
    plane = np.stack([u.ravel(), v.ravel(), np.zeros(u.size)], axis=1)  # a 1 cm grid, z = 0
    lift = np.eye(4)
    lift[2, 3] = 0.003
    assert surface_agreement(plane, plane, lift, 0.005) == 1.0
    lift[2, 3] = 0.006
    assert surface_agreement(plane, plane, lift, 0.005) == 0.0
    half = plane[plane[:, 0] < 0.055]  # the six columns x <= 5 cm of eleven
    assert surface_agreement(plane, half, np.eye(4), 0.005) == pytest.approx(66 / 121)


def test_point_tree_finds_the_nearest_point_strictly_within_the_radius_as_a_kd_tree():
    rng = np.random.default_rng(5)
    points = np.concatenate([rng.normal(0, 0.03, (400, 3)), rng.normal(0.2, 0.01, (50, 3))])
    points = np.concatenate([points, points[:20]])  # duplicates: either copy is the nearest
    queries = np.concatenate([rng.normal(0, 0.05, (300, 3)), [[5.0, 5.0, 5.0], [-1e3, 0, 0]]])
    tree = PointTree(points)
    for radius in (0.002, 0.01, 0.05):
        index, distance = tree.nearest(queries, radius)
        expected, _ = cKDTree(points).query(queries, distance_upper_bound=radius)
        np.testing.assert_array_equal(index >= 0, np.isfinite(expected))
        found = index >= 0
        np.testing.assert_allclose(distance[found], expected[found], rtol=0, atol=1e-15)
        gaps = np.linalg.norm(tree.points[index[found]] - queries[found], axis=1)
        np.testing.assert_allclose(gaps, distance[found], rtol=0, atol=1e-15)
    lone = PointTree(np.zeros((1, 3)))
    assert lone.nearest([[0.5, 0.0, 0.0]], 0.5)[0][0] == -1  # at the radius is outside
    assert lone.nearest([[0.5, 0.0, 0.0]], 0.5 + 1e-9)[0][0] == 0
    assert len(PointTree(np.zeros((0, 3)))) == 0
    assert PointTree(np.zeros((0, 3))).nearest(queries, 0.01)[0].max() == -1


def test_icps_on_one_shared_tree_are_open3ds_icps_each_on_its_own(mug_views):
    """Open3D's registration_icp (a tree of the target built by every call) and PointTree.icp
    (one tree for all) on the same real surfaces: the same transform (to float64 rounding of
    the sums, which Open3D's threads order differently) and the same fitness, also where the
    matches are two points or a line (a rank-deficient fit: Eigen's Jacobi SVD, not LAPACK's,
    picks Open3D's rotation among the equally good ones)."""
    import open3d as o3d

    registration = o3d.pipelines.registration

    def cloud(points):
        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))

    target = mug_views[0][2].points[mug_views[0][2].mask]
    other = mug_views[1][2].points[mug_views[1][2].mask]
    tree = PointTree(target)
    rng = np.random.default_rng(2)
    starts = []
    for _ in range(6):
        R = Rotation.from_rotvec(rng.normal(0, 0.05, 3)).as_matrix()
        starts.append(
            pose(R, target.mean(axis=0) - R @ other.mean(axis=0) + rng.normal(0, 0.004, 3))
        )
    starts.append(pose(np.eye(3), [1.0, 0.0, 0.0]))  # nothing within reach: init, fitness 0
    line = target[:1] + np.linspace(0, 0.02, 9)[:, None] * [1.0, 0.5, 0.0]  # matches on a line
    sources = [other, other[::7], target[other.shape[0] % 5 :: 3], target[:2] + 0.001, line]
    fitnesses = []
    for source in sources:
        for init in starts:
            for distance in (0.005, 0.01):
                want = registration.registration_icp(
                    cloud(source),
                    cloud(target),
                    distance,
                    init,
                    registration.TransformationEstimationPointToPoint(),
                    registration.ICPConvergenceCriteria(max_iteration=30),
                )
                T, fitness = tree.icp(source, init, distance)
                np.testing.assert_allclose(T, want.transformation, rtol=0, atol=1e-9)
                assert fitness == pytest.approx(want.fitness, abs=1e-12)
                fitnesses.append(fitness)
    assert min(fitnesses) == 0.0 and max(fitnesses) > 0.9  # both ends were exercised
    with pytest.raises(ValueError, match="max_distance must be positive"):
        tree.icp(other, np.eye(4), 0.0)


def test_roi_weights_give_the_roi_its_share_and_the_roi_alone_at_one():
    matched = np.zeros(50, dtype=bool)
    matched[:5] = True
    w = roi_weights(matched, 0.5)
    assert w[matched].sum() == pytest.approx(0.5) and w[~matched].sum() == pytest.approx(0.5)
    assert roi_weights(matched, None) is None and roi_weights(np.ones(5, bool), 0.5) is None
    rng = np.random.default_rng(4)
    source, target = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    np.testing.assert_allclose(
        kabsch(source, target, roi_weights(matched, 1.0)),
        kabsch(source[matched], target[matched]),
        atol=1e-10,
    )


def _slab(x0: float, x1: float, n: int = 50) -> np.ndarray:
    """(n, 3) gripper-frame points spread over x0 <= x <= x1 (y = z = 0)."""
    return np.stack([np.linspace(x0, x1, n), np.zeros(n), np.zeros(n)], axis=1)


def test_opening_width_lets_the_fingers_into_free_space():
    margin = GRASP_MARGIN
    wall = _slab(-0.005, 0.005)
    # A ring's wall pinched with a 2 cm opening, the far wall 7 cm away: the fingers fit into
    # the hole, the opening stays.
    ring = np.concatenate([wall, _slab(-0.075, -0.065)])
    assert opening_width(ring, 0.02, margin) == pytest.approx(0.02)
    # A solid 8 cm body: the opening covers it plus the margin.
    assert opening_width(_slab(-0.04, 0.04), 0.02, margin) == pytest.approx(0.08 + margin)
    # A second wall 12-16 mm from the centre lies under a finger opened to 2 cm (its 8 mm slab
    # spans 10-18 mm): the opening grows past it, to 2 * (16 + 5) mm.
    near = np.concatenate([wall, _slab(-0.016, -0.012)])
    assert opening_width(near, 0.02, margin) == pytest.approx(2 * (0.016 + margin / 2))
    # Nothing between the fingers: the experience's opening.
    assert opening_width(np.zeros((0, 3)), 0.05, margin) == pytest.approx(0.05)
    with pytest.raises(ValueError, match="margin must be positive"):
        opening_width(wall, 0.0, 0.0)


def test_roi_is_the_surface_between_the_fingers():
    # A plane z = 1 m in front of the camera; a grasp approaching it along +z with its origin
    # 1 cm behind the surface: the ROI is the rectangle |x| <= w/2 + slack, |y| <= 2 cm.
    S = 41
    xs = (np.arange(S) - 20) * 0.005 + 0.0013  # no point exactly on a boundary
    points = np.stack([*np.meshgrid(xs, xs, indexing="xy"), np.ones((S, S))], axis=-1)
    mask = np.ones((S, S), bool)
    grasp = pose(np.eye(3), [0.0, 0.0, 1.01])
    roi = roi_mask(points, mask, grasp, width=0.06)
    expected = (np.abs(points[..., 0]) <= 0.035) & (np.abs(points[..., 1]) <= 0.02)
    np.testing.assert_array_equal(roi, expected)


def test_clusters_group_nearby_grasps_and_ignore_the_finger_swap():
    R0 = np.eye(3)
    flip = Rotation.from_euler("z", np.pi).as_matrix()
    tilt = Rotation.from_euler("x", 10, degrees=True).as_matrix()
    poses = [
        pose(R0, [0, 0, 1]),
        pose(R0 @ flip, [0.02, 0, 1]),  # the same grasp with the fingers swapped
        pose(tilt, [0, 0.02, 1]),
        pose(R0, [0.3, 0, 1]),  # far away
        pose(Rotation.from_euler("x", 40, degrees=True).as_matrix(), [0, 0, 1]),  # turned
    ]
    scores = [0.5, 0.4, 0.3, 0.9, 0.2]
    clusters = cluster_grasps(poses, [0.05] * 5, scores)
    assert sorted(sorted(c.members) for c in clusters) == [[0, 1, 2], [3], [4]]
    best = clusters[0]
    assert best.members == [0, 1, 2] and best.score == pytest.approx(1.2)
    # Its pose is the score-weighted mean: translation exactly, rotation between 0 and 10 deg.
    np.testing.assert_allclose(best.T_cam_grasp[:3, 3], [0.008 / 1.2, 0.006 / 1.2, 1.0])
    _, angle = grasp_distance(best.T_cam_grasp, poses[0])
    assert 0 < angle < 10 * 0.3 / 1.2 + 0.5
    np.testing.assert_allclose(mean_pose([poses[0], poses[1]])[:3, :3], R0, atol=1e-12)


def test_fusion_follows_the_papers_rule():
    candidates = [
        pose(np.eye(3), [0, 0, 1]),
        pose(np.eye(3), [0.5, 0, 1]),
        pose(np.eye(3), [1, 0, 1]),
    ]
    experience = [
        pose(np.eye(3), [0.01, 0, 1]),
        pose(np.eye(3), [0.0, 0.02, 1]),
        pose(np.eye(3), [1.0, 0.03, 1]),
    ]
    final = fuse_scores(candidates, [2.0, 4.0, 3.0], experience, [0.8, 0.6, 0.4])
    # normalised baseline scores 0, 1, 0.5; experience scores mean(0.8, 0.6), none, 0.4
    np.testing.assert_allclose(final, [(0 + 0.7) / 2, (1 + 0) / 2, (0.5 + 0.4) / 2])


def test_offline_metric_ignores_rotation_about_the_approach():
    truth = pose(np.eye(3), [0, 0, 1])
    about_z = pose(Rotation.from_euler("z", 80, degrees=True).as_matrix(), [0.03, 0, 1])
    tilted = pose(Rotation.from_euler("y", 20, degrees=True).as_matrix(), [0, 0, 1])
    assert grasp_error(about_z, truth) == pytest.approx((0.03, 0.0), abs=1e-5)
    assert grasp_is_correct(about_z, truth) and not grasp_is_correct(tilted, truth)
    assert grasp_error(tilted, truth)[1] == pytest.approx(20.0)
