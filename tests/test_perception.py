"""Segmentation from depth alone and the two grasp baselines, against scenes built here.

The scenes are independent of the code under test: the table and the floor are planes intersected
analytically with the camera's pixel rays, objects are MuJoCo renders (their own mask is the
truth), and the baselines' clouds are sampled from analytic cylinders and boxes with their exact
outward normals, keeping only the surfaces that face the camera.
"""

from __future__ import annotations

import numpy as np
import pytest

from render.camera import HSR_HEAD, backproject, pixel_rays
from render.objects import make_procedural
from render.preprocess import surface_normals
from robot.baselines import HAND, Candidate, antipodal_grasps, fit_hand, heightmap_grasps
from robot.segmentation import SegmentationError, segment_object

K = HSR_HEAD.K
H, W = HSR_HEAD.height, HSR_HEAD.width
TILT = 0.675  # HSR's neutral head tilt, radians down
UP = np.array([0.0, -np.cos(TILT), -np.sin(TILT)])  # world up in the camera frame
FORWARD = np.array([0.0, -np.sin(TILT), np.cos(TILT)])  # horizontal, away from the camera
LATERAL = np.array([1.0, 0.0, 0.0])
CAMERA_ABOVE_TABLE = 0.55  # camera 1.0 m above the floor, table 0.45 m high
CAMERA_ABOVE_FLOOR = 1.0
TABLE_PLANE = np.append(UP, CAMERA_ABOVE_TABLE)
TABLE_CENTRE = np.array([0.0, 0.0, CAMERA_ABOVE_TABLE / np.sin(TILT)])  # on the optical axis
MAX_OPENING = 0.135


# ----------------------------------------------------------------------------- scenes


def plane_depth(normal: np.ndarray, distance: float) -> np.ndarray:
    """(H, W) depth of the plane ``normal . p + distance = 0`` (0 where a ray misses it)."""
    rays = pixel_rays(K, H, W)
    along = rays @ normal
    with np.errstate(divide="ignore"):
        depth = -distance / along
    return np.where(along < 0, depth, 0.0)


def table_depth(half_lateral: float = 0.6, half_forward: float = 0.4) -> np.ndarray:
    """(H, W) depth of a 1.2 x 0.8 m table top centred where the optical axis meets it."""
    depth = plane_depth(UP, CAMERA_ABOVE_TABLE)
    offset = backproject(depth, K) - TABLE_CENTRE
    inside = (np.abs(offset @ LATERAL) <= half_lateral) & (np.abs(offset @ FORWARD) <= half_forward)
    return np.where(inside, depth, 0.0)


def robot_body_depth() -> np.ndarray:
    """(H, W) a surface 0.45 m ahead across the image's bottom 40 rows: the robot's own body,
    above the table plane but outside the table's extent."""
    depth = np.zeros((H, W))
    depth[H - 40 :, :] = 0.45
    return depth


def composite(*depths: np.ndarray) -> np.ndarray:
    """(H, W) float32 nearest return of several depth images (0 = no return)."""
    stacked = np.stack([np.where(d > 0, d, np.inf) for d in depths])
    nearest = stacked.min(axis=0)
    return np.where(np.isfinite(nearest), nearest, 0.0).astype(np.float32)


def standing_pose(extents: np.ndarray, at: np.ndarray, yaw: float) -> np.ndarray:
    """(4, 4) T_cam_obj of a canonical object (origin at its bounding-box centre, z up) standing
    on the table at ``at`` (3,), turned by ``yaw`` about the table's normal."""
    x = np.cos(yaw) * LATERAL + np.sin(yaw) * FORWARD
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(UP, x), UP])
    T[:3, 3] = at + UP * extents[2] / 2
    return T


@pytest.fixture(scope="module")
def renderer():
    from render.view_scene import ObjectViewRenderer

    objects = [make_procedural("mug", 0, 0), make_procedural("can", 1, 0)]
    objects.append(make_procedural("box", 0, 0))
    r = ObjectViewRenderer(objects, W, H)
    yield r
    r.close()


def render_standing(renderer, index: int, at: np.ndarray, yaw: float) -> np.ndarray:
    extents = renderer.objects[index].extents
    return renderer.depth(index, standing_pose(extents, at, yaw), np.ones(3), K)


def background() -> list[np.ndarray]:
    return [table_depth(), plane_depth(UP, CAMERA_ABOVE_FLOOR), robot_body_depth()]


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


# ----------------------------------------------------------------------------- segmentation


@pytest.mark.parametrize("index, yaw", [(0, 0.4), (1, 1.1)])
def test_segments_the_object_standing_on_the_table(renderer, index, yaw):
    obj = render_standing(renderer, index, TABLE_CENTRE + 0.05 * LATERAL, yaw)
    scene = composite(*background(), obj)
    seg = segment_object(scene, K)

    visible = (obj > 0) & (obj <= scene)
    heights = backproject(scene, K) @ UP + CAMERA_ABOVE_TABLE
    away_from_contact = heights > 0.015  # the thin band at the contact is not judged
    assert iou(seg.mask & away_from_contact, visible & away_from_contact) > 0.95
    assert iou(seg.mask, visible) > 0.9
    assert not (seg.mask & (robot_body_depth() > 0)).any()
    angle = np.degrees(np.arccos(np.clip(seg.plane[:3] @ UP, -1, 1)))
    assert angle < 1.0
    assert abs(seg.plane[3] - CAMERA_ABOVE_TABLE) < 0.005
    assert seg.points.shape == (int(seg.mask.sum()), 3)
    np.testing.assert_allclose(seg.points, backproject(scene, K)[seg.mask])
    assert seg.planes_found >= 2  # table and floor
    assert seg.clusters >= 1 and seg.table_inliers > 100_000


def test_segmentation_is_reproducible(renderer):
    scene = composite(*background(), render_standing(renderer, 0, TABLE_CENTRE, 0.4))
    a, b = segment_object(scene, K, rng_seed=3), segment_object(scene, K, rng_seed=3)
    assert np.array_equal(a.mask, b.mask)
    np.testing.assert_array_equal(a.plane, b.plane)


def test_picks_the_largest_cluster_or_the_one_nearest_the_image_centre(renderer):
    can = render_standing(renderer, 1, TABLE_CENTRE, 0.0)  # on the optical axis
    box = render_standing(renderer, 2, TABLE_CENTRE + 0.3 * LATERAL, 0.0)  # 19 cm face ahead
    scene = composite(*background(), can, box)
    assert (box > 0).sum() > (can > 0).sum()
    largest = segment_object(scene, K, pick="largest")
    centre = segment_object(scene, K, pick="centre")
    assert largest.clusters >= 2
    assert iou(largest.mask, (box > 0) & (box <= scene)) > 0.9
    assert iou(centre.mask, (can > 0) & (can <= scene)) > 0.9


def test_empty_or_invalid_depth_is_an_error():
    with pytest.raises(SegmentationError, match="no valid depth"):
        segment_object(np.zeros((H, W), np.float32), K)
    with pytest.raises(SegmentationError, match="no valid depth"):
        segment_object(np.full((H, W), np.nan, np.float32), K)
    with pytest.raises(SegmentationError, match="float metres"):
        segment_object(np.zeros((H, W), np.uint16), K)


def test_a_bare_table_is_an_error():
    with pytest.raises(SegmentationError, match="nothing above the table"):
        segment_object(composite(*background()), K)


def test_a_wall_alone_has_no_table():
    wall = np.full((H, W), 1.5, np.float32)  # fronto-parallel: its normal is 90 deg from up
    with pytest.raises(SegmentationError, match="no horizontal plane"):
        segment_object(wall, K)


# ----------------------------------------------------------------------------- clouds


def object_frame(yaw: float) -> np.ndarray:
    """(3, 3) columns: object x, y, z (= up) in the camera frame, x turned by ``yaw`` from the
    camera's lateral axis towards forward."""
    return standing_pose(np.zeros(3), TABLE_CENTRE, yaw)[:3, :3]


def facing_camera(points: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    keep = np.sum(normals * -points, axis=1) > 1e-9
    return points[keep], normals[keep]


def cylinder_cloud(radius: float, height: float, spacing: float = 0.002):
    """Visible (N, 3) points and outward normals of a cylinder standing at the table centre."""
    R = object_frame(0.0)
    n_around, n_up = int(2 * np.pi * radius / spacing), int(height / spacing)
    a, h = np.meshgrid(
        np.arange(n_around) * 2 * np.pi / n_around, (np.arange(n_up) + 0.5) * spacing
    )
    side = np.stack([radius * np.cos(a), radius * np.sin(a), h], -1).reshape(-1, 3)
    side_n = np.stack([np.cos(a), np.sin(a), 0 * a], -1).reshape(-1, 3)
    g = np.arange(-radius, radius, spacing) + spacing / 2
    X, Y = np.meshgrid(g, g)
    inside = radius**2 >= X**2 + Y**2
    cap = np.stack([X[inside], Y[inside], np.full(inside.sum(), height)], -1)
    cap_n = np.tile([0.0, 0.0, 1.0], (len(cap), 1))
    points = np.concatenate([side, cap]) @ R.T + TABLE_CENTRE
    return facing_camera(points, np.concatenate([side_n, cap_n]) @ R.T)


def box_cloud(size: tuple[float, float, float], yaw: float, spacing: float = 0.002):
    """Visible (N, 3) points and outward normals of a box (x, y, z sizes) standing at the table
    centre, turned by ``yaw``; also its (3, 3) axes."""
    R = object_frame(yaw)
    points, normals = [], []
    for axis in range(3):
        u, v = [i for i in range(3) if i != axis]
        A, B = np.meshgrid(
            *(np.arange(-size[i] / 2, size[i] / 2, spacing) + spacing / 2 for i in (u, v))
        )
        for sign in (-1.0, 1.0):
            face = np.zeros((A.size, 3))
            face[:, u], face[:, v], face[:, axis] = A.ravel(), B.ravel(), sign * size[axis] / 2
            points.append(face)
            normals.append(np.tile(sign * np.eye(3)[axis], (A.size, 1)))
    local = np.concatenate(points) + np.array([0.0, 0.0, size[2] / 2])
    p, n = facing_camera(local @ R.T + TABLE_CENTRE, np.concatenate(normals) @ R.T)
    return p, n, R


def fingertip_heights(c: Candidate) -> np.ndarray:
    """(8,) heights above the true table of the pads' corners at the origin's level and at the
    tips (origin +- width/2 along x, +- pad half width along y)."""
    T = c.T_cam_grasp
    corners = [
        T[:3, 3] + sx * c.width / 2 * T[:3, 0] + sy * HAND.pad_half_width * T[:3, 1] + z * T[:3, 2]
        for sx in (-1, 1)
        for sy in (-1, 1)
        for z in (0.0, HAND.tip)
    ]
    return np.array(corners) @ UP + CAMERA_ABOVE_TABLE


def assert_feasible(candidates: list[Candidate]) -> None:
    for c in candidates:
        assert 0 < c.width <= MAX_OPENING
        assert c.score >= 0
        assert fingertip_heights(c).min() >= 0.0
        np.testing.assert_allclose(
            c.T_cam_grasp[:3, :3].T @ c.T_cam_grasp[:3, :3], np.eye(3), atol=1e-9
        )
        np.testing.assert_allclose(np.linalg.det(c.T_cam_grasp[:3, :3]), 1.0, atol=1e-9)


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two lines (directions up to sign), degrees."""
    return float(np.degrees(np.arccos(np.clip(abs(a @ b), 0.0, 1.0))))


# ----------------------------------------------------------------------------- antipodal


def test_antipodal_closes_a_cylinder_across_its_diameter():
    points, normals = cylinder_cloud(radius=0.035, height=0.12)
    grasps = antipodal_grasps(points, normals, TABLE_PLANE, rng=np.random.default_rng(0))
    raw = antipodal_grasps(
        points, normals, TABLE_PLANE, rng=np.random.default_rng(0), cluster=False
    )
    assert grasps and len(raw) >= len(grasps)
    best = grasps[0]
    assert abs(angle_deg(best.T_cam_grasp[:3, 0], UP) - 90.0) <= 10.0
    assert 0.07 <= best.width <= 0.085
    assert [g.score for g in grasps] == sorted((g.score for g in grasps), reverse=True)
    assert sum(g.support for g in grasps) == len(raw)
    assert_feasible(raw)
    assert_feasible(grasps)


def test_antipodal_is_deterministic_given_the_rng():
    points, normals = cylinder_cloud(radius=0.035, height=0.12)
    a = antipodal_grasps(points, normals, TABLE_PLANE, rng=np.random.default_rng(7), samples=40)
    b = antipodal_grasps(points, normals, TABLE_PLANE, rng=np.random.default_rng(7), samples=40)
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.T_cam_grasp, y.T_cam_grasp)
        assert (x.width, x.score, x.kind) == (y.width, y.score, y.kind)


def pads_clear_of_box(c: Candidate, R: np.ndarray, size: tuple[float, float, float]) -> bool:
    """Whether both finger pads (at the origin's level, the tips and the palm end) lie outside
    the true solid box (axes R (3, 3), sizes in metres, standing at the table centre): a check
    that sees the faces the camera does not."""
    T = c.T_cam_grasp
    for side in (-1.0, 1.0):
        for z in (0.0, HAND.tip, -HAND.reach):
            pad = T[:3, 3] + side * c.width / 2 * T[:3, 0] + z * T[:3, 2]
            local = R.T @ (pad - TABLE_CENTRE) - np.array([0.0, 0.0, size[2] / 2])
            if np.all(np.abs(local) < np.array(size) / 2 - 0.002):
                return False
    return True


def test_antipodal_rejects_closing_across_a_20cm_face():
    size = (0.20, 0.07, 0.10)
    points, normals, R = box_cloud(size, yaw=0.0)
    raw = antipodal_grasps(
        points, normals, TABLE_PLANE, rng=np.random.default_rng(0), cluster=False
    )
    assert raw
    assert_feasible(raw)
    assert all(pads_clear_of_box(c, R, size) for c in raw)
    for c in raw:  # closing near the long axis only pinches a corner, never across the middle
        if angle_deg(c.T_cam_grasp[:3, 0], R[:, 0]) < 20.0:
            assert abs((c.T_cam_grasp[:3, 3] - TABLE_CENTRE) @ R[:, 0]) > 0.03
    across_depth = [c for c in raw if angle_deg(c.T_cam_grasp[:3, 0], R[:, 1]) < 20.0]
    assert across_depth
    assert all(0.07 <= c.width <= 0.1 for c in across_depth)


def test_a_side_grasp_across_the_20cm_face_is_too_wide():
    points, _, R = box_cloud((0.20, 0.07, 0.10), yaw=0.0)
    front = TABLE_CENTRE - 0.035 * R[:, 1] + 0.05 * UP  # middle of the face towards the camera
    pose = np.eye(4)
    pose[:3, :3] = np.column_stack([R[:, 0], np.cross(R[:, 1], R[:, 0]), R[:, 1]])
    pose[:3, 3] = front + HAND.reach * R[:, 1]  # palm face on the surface, as the baselines start
    fit = fit_hand(points, pose[None], TABLE_PLANE)
    assert not fit.valid[0]
    assert fit.widths[0] > MAX_OPENING


# ----------------------------------------------------------------------------- height map


@pytest.mark.parametrize("yaw", [0.0, 0.45, 2.5])
def test_heightmap_top_grasp_closes_across_the_narrow_side_of_a_box_top(yaw):
    points, _, R = box_cloud((0.06, 0.10, 0.15), yaw=yaw)
    grasps = heightmap_grasps(points, TABLE_PLANE)
    raw = heightmap_grasps(points, TABLE_PLANE, cluster=False)
    assert_feasible(raw)
    assert all(pads_clear_of_box(c, R, (0.06, 0.10, 0.15)) for c in raw)
    tops = [g for g in grasps if g.kind == "top"]
    assert tops
    best = tops[0]
    offset = best.T_cam_grasp[:3, 3] - (TABLE_CENTRE + 0.15 * UP)
    assert np.linalg.norm(offset - (offset @ UP) * UP) <= 0.015
    assert angle_deg(best.T_cam_grasp[:3, 0], R[:, 0]) <= 10.0
    assert 0.06 <= best.width <= 0.08
    assert angle_deg(best.T_cam_grasp[:3, 2], UP) < 1.0 and best.T_cam_grasp[:3, 2] @ UP < 0
    assert fingertip_heights(best).max() < 0.15  # the fingers reach down the sides


def test_heightmap_front_grasps_approach_horizontally_from_the_camera():
    points, _, _ = box_cloud((0.06, 0.10, 0.15), yaw=0.45)
    fronts = [g for g in heightmap_grasps(points, TABLE_PLANE) if g.kind == "front"]
    assert fronts
    for g in fronts:
        approach = g.T_cam_grasp[:3, 2]
        assert abs(approach @ UP) < 1e-6
        assert approach @ (g.T_cam_grasp[:3, 3] - (g.T_cam_grasp[:3, 3] @ UP) * UP) > 0
        assert 0.04 <= g.T_cam_grasp[:3, 3] @ UP + CAMERA_ABOVE_TABLE <= 0.11  # mid height


def test_heightmap_proposes_nothing_wider_than_the_hand():
    points, _, _ = box_cloud((0.20, 0.20, 0.05), yaw=0.3)
    raw = heightmap_grasps(points, TABLE_PLANE, cluster=False)
    assert_feasible(raw)
    for g in raw:  # only corner pinches fit: nothing closes across the 20 cm middle
        offset = g.T_cam_grasp[:3, 3] - TABLE_CENTRE
        assert np.linalg.norm(offset - (offset @ UP) * UP) > 0.05


def ring_cloud(inner: float, outer: float, height: float, spacing: float = 0.002):
    """Visible (N, 3) points and normals of a flat ring (a tape roll lying on the table at its
    centre), without the bottom 6 mm that segmentation leaves to the contact band."""
    R = object_frame(0.0)
    points, normals = [], []
    for radius, outward in ((outer, 1.0), (inner, -1.0)):
        n_around, n_up = int(2 * np.pi * radius / spacing), int(height / spacing)
        a, h = np.meshgrid(
            np.arange(n_around) * 2 * np.pi / n_around, (np.arange(n_up) + 0.5) * spacing
        )
        points.append(np.stack([radius * np.cos(a), radius * np.sin(a), h], -1).reshape(-1, 3))
        normals.append(outward * np.stack([np.cos(a), np.sin(a), 0 * a], -1).reshape(-1, 3))
    g = np.arange(-outer, outer, spacing) + spacing / 2
    X, Y = np.meshgrid(g, g)
    r2 = X**2 + Y**2
    top = (r2 <= outer**2) & (r2 >= inner**2)
    points.append(np.stack([X[top], Y[top], np.full(top.sum(), height)], -1))
    normals.append(np.tile([0.0, 0.0, 1.0], (int(top.sum()), 1)))
    local, local_normals = np.concatenate(points), np.concatenate(normals)
    seen = local[:, 2] > 0.006
    return facing_camera(local[seen] @ R.T + TABLE_CENTRE, local_normals[seen] @ R.T)


def test_heightmap_pinches_the_wall_of_a_flat_tape_roll():
    """A 12 mm tape roll: too little wall is seen for the antipodal baseline's 1 cm of visible
    grip, but the height map pinches the 21 mm wall from above, one finger in the hole."""
    inner, outer = 0.040, 0.061
    points, normals = ring_cloud(inner, outer, 0.0123)
    assert not antipodal_grasps(points, normals, TABLE_PLANE, rng=np.random.default_rng(0))
    tops = [g for g in heightmap_grasps(points, TABLE_PLANE) if g.kind == "top"]
    assert tops
    assert_feasible(tops)
    best = tops[0]
    offset = best.T_cam_grasp[:3, 3] - TABLE_CENTRE
    assert inner < np.linalg.norm(offset - (offset @ UP) * UP) < outer
    assert outer - inner <= best.width <= outer - inner + 0.015
    assert fingertip_heights(best).min() < 0.012  # the pads reach below the roll's top
    radial = offset - (offset @ UP) * UP
    assert angle_deg(best.T_cam_grasp[:3, 0], radial / np.linalg.norm(radial)) <= 25.0


# ----------------------------------------------------------------------------- together


def test_segmented_view_feeds_both_baselines(renderer):
    scene = composite(*background(), render_standing(renderer, 1, TABLE_CENTRE, 0.3))
    seg = segment_object(scene, K)
    normals = surface_normals(scene, seg.mask, K)[seg.mask]
    antipodal = antipodal_grasps(seg.points, normals, seg.plane, rng=np.random.default_rng(0))
    height = heightmap_grasps(seg.points, seg.plane)
    assert antipodal and height
    assert_feasible(antipodal)
    assert_feasible(height)
