"""keep_bottom (robot/footprint.py) on analytic scenes: a table plane intersected with the pixel
rays and boxes ray-cast by Open3D (tests/raycast.py), so every pixel's surface and height is
known independently of the segmentation."""

from __future__ import annotations

import numpy as np
import trimesh
from raycast import raycast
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
from robot.segmentation import segment_clusters, segment_object

BAND = 0.006  # segmentation's min_height
R_CAM_TABLE = np.column_stack([[1.0, 0.0, 0.0], FORWARD, UP])  # table frame: x right, z up


def scene(boxes: list[tuple[tuple[float, float, float], float, float]]):
    """(depth (H, W), the boxes' pixels (H, W) bool, every pixel's point in the table frame
    (H, W, 3), metres) of axis-aligned boxes ``(extents, x, lift)`` on the table: each centred
    ``x`` metres right of where the optical axis meets the table, its bottom ``lift`` above it;
    the floor beyond the table."""
    meshes = []
    for extents, x, lift in boxes:
        box = trimesh.creation.box(extents=extents)
        box.apply_translation([x, 0.0, lift + extents[2] / 2])
        meshes.append(box)
    mesh = trimesh.util.concatenate(meshes)
    objects = raycast(mesh.vertices @ R_CAM_TABLE.T + TABLE_CENTRE, mesh.faces, K, H, W)[0]
    table = table_depth()
    seen = (objects > 0) & ((table == 0) | (objects < table))
    depth = composite(table, plane_depth(UP, CAMERA_ABOVE_FLOOR), objects)
    return depth, seen, (backproject(depth, K) - TABLE_CENTRE) @ R_CAM_TABLE


def test_keeps_a_box_bottom_and_nothing_beside_it():
    depth, seen, at = scene([((0.06, 0.06, 0.1), 0.0, 0.0)])
    bottom = seen & (at[..., 2] < BAND)
    plain = segment_object(depth, K).mask
    kept = segment_object(depth, K, keep_bottom=True).mask
    assert bottom.sum() > 100  # two walls' lowest 6 mm, a few pixels tall
    assert (plain & bottom).sum() < 0.05 * bottom.sum()
    assert (kept & bottom).sum() > 0.8 * bottom.sum()
    assert not (kept & ~seen).any()  # no table pixel
    assert (kept & plain).sum() == plain.sum()


def test_leaves_the_table_under_an_overhang_out():
    # A 12 x 12 cm slab 2 cm above the table on a 3 cm post, and the box of the first test beside
    # it: the table is seen under the slab's front, inside the cluster's footprint; the box's
    # bottom still comes back.
    depth, seen, at = scene(
        [((0.03, 0.03, 0.02), -0.08, 0.0), ((0.12, 0.12, 0.02), -0.08, 0.02)]
        + [((0.06, 0.06, 0.1), 0.08, 0.0)]
    )
    kept = np.any([s.mask for s in segment_clusters(depth, K, keep_bottom=True)], axis=0)
    plain = np.any([s.mask for s in segment_clusters(depth, K)], axis=0)
    slab = (np.abs(at[..., 0] + 0.08) < 0.06) & (np.abs(at[..., 1]) < 0.06)
    under = ~seen & slab & (np.abs(at[..., 2]) < BAND)
    assert under.sum() > 100
    assert not (kept & under).any()
    assert ((kept & ~plain) & seen)[:, W // 2 :].sum() > 50
