"""keep_bottom (robot/footprint.py) on analytic scenes: a table plane intersected with the pixel
rays and boxes ray-cast by Open3D (tests/raycast.py), so every pixel's surface and height is
known independently of the segmentation; and the offline experiments' rendered views take it
on."""

from __future__ import annotations

import numpy as np
import trimesh
from raycast import raycast
from scipy.ndimage import binary_dilation
from test_perception import (
    CAMERA_ABOVE_FLOOR,
    FORWARD,
    TABLE_CENTRE,
    UP,
    H,
    K,
    W,
    composite,
    plane_depth,
    table_depth,
)

from render.camera import backproject
from robot.footprint import bottom_points, curtain
from robot.segmentation import segment_clusters, segment_object

BAND = 0.006  # segmentation's min_height
R_CAM_TABLE = np.column_stack([[1.0, 0.0, 0.0], FORWARD, UP])  # table frame: x right, z up
BOX = (0.06, 0.06, 0.1)  # a box standing on the table: 6 x 6 cm, 10 cm tall


def frustum(bottom: tuple[float, float], top: tuple[float, float], height: float):
    """A box whose rectangular (x, y) section grows from ``bottom`` to ``top`` over ``height``
    (metres), its bottom at z = 0, centred on the z axis."""
    corners = [
        (sx * w / 2, sy * d / 2, z)
        for (w, d), z in ((bottom, 0.0), (top, height))
        for sx in (-1, 1)
        for sy in (-1, 1)
    ]
    return trimesh.convex.convex_hull(np.array(corners))


def scene(meshes: list[tuple[trimesh.Trimesh, float, float]]):
    """(depth (H, W), the meshes' pixels (H, W) bool, every pixel's point in the table frame
    (H, W, 3), metres) of ``(mesh, x, lift)`` on the table: each moved ``x`` metres right of
    where the optical axis meets the table and ``lift`` up; the floor beyond the table."""
    moved = [m.copy().apply_translation([x, 0.0, lift]) for m, x, lift in meshes]
    mesh = trimesh.util.concatenate(moved)
    objects = raycast(mesh.vertices @ R_CAM_TABLE.T + TABLE_CENTRE, mesh.faces, K, H, W)[0]
    table = table_depth()
    seen = (objects > 0) & ((table == 0) | (objects < table))
    depth = composite(table, plane_depth(UP, CAMERA_ABOVE_FLOOR), objects)
    return depth, seen, (backproject(depth, K) - TABLE_CENTRE) @ R_CAM_TABLE


def box(extents: tuple[float, float, float]) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=extents).apply_translation([0.0, 0.0, extents[2] / 2])


def test_keeps_the_bottom_of_a_flaring_box_and_no_table():
    # Walls flaring out 20 degrees: the curtain from their lowest points above the band hangs
    # up to 3.6 mm in front of the foot, over the table; the clearance keeps that table out.
    flare = BOX[0] + 2 * BOX[2] * np.tan(np.radians(20))
    depth, seen, at = scene([(frustum(BOX[:2], (flare, flare), BOX[2]), 0.0, 0.0)])
    bottom = seen & (at[..., 2] < BAND)
    plain = segment_object(depth, K).mask
    kept = segment_object(depth, K, keep_bottom=True).mask
    assert bottom.sum() > 50  # two walls' lowest 6 mm, a few pixels tall
    assert (plain & bottom).sum() < 0.05 * bottom.sum()
    assert (kept & bottom).sum() > 0.8 * bottom.sum()
    assert not (kept & ~seen).any()  # no table pixel
    assert (kept & plain).sum() == plain.sum()


def test_the_curtain_leaves_the_table_under_an_overhang_out():
    # The box with a 5 cm shelf, 1 cm thick, sticking out of its right side 2 cm above the
    # table: one cluster, its foot low, the table seen under the shelf right beside it in the
    # image. With no clearance (every band pixel counts, however low) the curtain alone decides.
    depth, seen, at = scene([(box(BOX), 0.0, 0.0), (box((0.05, 0.06, 0.01)), 0.055, 0.02)])
    (cluster,) = segment_clusters(depth, K)
    valid = depth > 0
    added = np.zeros_like(valid)
    added[valid] = bottom_points(
        backproject(depth, K)[valid],
        valid,
        K,
        cluster.plane,
        cluster.mask[valid],
        BAND,
        sigmas=-1e9,
        floor=-np.inf,
    )
    shelf = (at[..., 0] > 0.03) & (at[..., 0] < 0.08) & (np.abs(at[..., 1]) < 0.03)
    under = ~seen & shelf & (np.abs(at[..., 2]) < BAND)
    assert (under & binary_dilation(cluster.mask, np.ones((3, 3), dtype=bool))).sum() > 20
    assert not (added & ~seen).any()  # under the shelf or anywhere else
    bottom = seen & (at[..., 2] < BAND)
    assert (added & bottom).sum() > 0.8 * bottom.sum()


def test_a_band_pixel_cut_off_from_the_cluster_stays_out():
    # One of the flaring box's bottom pixels, its eight neighbours without a return: still under
    # the curtain and clear of the table, but no longer connected to the cluster in the image.
    flare = BOX[0] + 2 * BOX[2] * np.tan(np.radians(20))
    depth, seen, at = scene([(frustum(BOX[:2], (flare, flare), BOX[2]), 0.0, 0.0)])
    plain = segment_object(depth, K).mask
    rows, cols = np.nonzero(segment_object(depth, K, keep_bottom=True).mask & ~plain)
    r, c = rows[len(rows) // 2], cols[len(rows) // 2]
    ring = np.zeros_like(plain)
    ring[r - 1 : r + 2, c - 1 : c + 2] = True
    ring[r, c] = False
    depth = np.where(ring, 0.0, depth).astype(np.float32)
    cut = segment_object(depth, K, keep_bottom=True)
    valid = depth > 0
    low = cut.mask[valid] & (backproject(depth, K)[valid] @ cut.plane[:3] + cut.plane[3] < 0.01)
    assert curtain(backproject(depth, K)[valid][low], K, cut.plane, depth.shape)[r, c]
    assert seen[r, c] and 0.0005 < at[r, c, 2] < BAND
    assert not cut.mask[r, c]
    assert (cut.mask & ~plain).sum() >= len(rows) - 9


def test_the_offline_views_keep_the_bottom_when_asked():
    """``evaluate.py offline`` and ``semantic`` take ``--config.keep_bottom`` through their views:
    the same rendered depth, and the mask with the bottom holds the one without plus more."""
    from render.objects import make_procedural
    from robot.experiments.offline import table_views

    can = make_procedural("can", 5, seed=0)
    ((plain,),), ((kept,),) = (table_views([can], 1, seed=3, keep_bottom=k) for k in (False, True))
    assert np.array_equal(plain.depth, kept.depth)
    assert not (plain.mask & ~kept.mask).any() and kept.mask.sum() > plain.mask.sum()
