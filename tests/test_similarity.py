"""Tests of the rule that no two objects of a dataset are equal up to per-axis scale
(render/objects/similarity.py, its use in render/generate.py)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from conftest import REPO, SMOKE, TINY_FLAGS
from shapely.geometry import box

import render.objects.procedural as procedural
import render.objects.shapes as shapes
from configs.loader import load_config
from render.generate import main
from render.objects import make_procedural, procedural_classes
from render.objects.similarity import (
    SCALE_EQUIVALENT_DISTANCE,
    axis_rotations,
    refined_surface_distances,
    scale_equivalent_pairs,
    shape_distance,
    shape_signature,
    surface_distances,
)

SPACING = 0.0035  # mesh spacing of the configs' 5 mm point spacing


def test_axis_rotations_are_the_24_proper_rotations_of_the_cube():
    rotations = axis_rotations()
    assert len({r.tobytes() for r in rotations}) == 24
    np.testing.assert_allclose(
        np.einsum("rij,rkj->rik", rotations, rotations), np.eye(3)[None] * np.ones((24, 1, 1))
    )
    np.testing.assert_allclose(np.linalg.det(rotations), 1.0)
    products = {np.round(a @ b).tobytes() for a in rotations for b in rotations}
    assert products == {r.tobytes() for r in rotations}  # a group: closed under products


def test_searched_surface_distances_bound_the_exact_ones():
    """Against the brute-force closest point over every face: the face search never undercuts
    it, and the refined search matches it where the distances are largest."""
    signature = shape_signature(make_procedural("mug", 0, 0, 0.01).mesh)
    rng = np.random.default_rng(1)
    points = signature.points[:128] + rng.normal(scale=0.01, size=(128, 3))
    faces = len(signature.triangles)
    closest = trimesh.triangles.closest_point(
        np.tile(signature.triangles, (len(points), 1, 1)), np.repeat(points, faces, axis=0)
    )
    exact = np.linalg.norm(closest - np.repeat(points, faces, axis=0), axis=1)
    exact = exact.reshape(len(points), faces).min(axis=1)
    assert np.all(surface_distances(points, signature) >= exact - 1e-12)
    refined = refined_surface_distances(points, signature)
    assert np.all(refined >= exact - 1e-12)
    assert refined.max() == pytest.approx(exact.max(), abs=1e-12)


@pytest.mark.parametrize("class_name", ["mug", "box"])
def test_a_scaled_rotated_copy_is_the_same_shape(class_name):
    """A per-axis scaled copy lying on another face has the same normalised surface (distance 0
    up to the search's error); re-meshed at 1.4 times the spacing, the chords of curved parts
    move by spacing^2 / (8 r), well below the threshold."""
    original = make_procedural(class_name, 1, 0, 0.005).mesh
    turn = trimesh.transformations.rotation_matrix(np.pi / 2.0, [1.0, 0.0, 0.0])
    copies = []
    for spacing in (0.005, 0.007):
        copy = make_procedural(class_name, 1, 0, spacing).mesh.copy()
        copy.apply_scale([1.4, 0.8, 1.15])
        copy.apply_transform(turn)
        copies.append(copy)
    pairs = scale_equivalent_pairs([original, *copies])
    assert [(i, j) for i, j, _ in pairs] == [(0, 1), (0, 2), (1, 2)]
    assert pairs[0][2] < 0.1 * SCALE_EQUIVALENT_DISTANCE
    assert all(distance < 0.5 * SCALE_EQUIVALENT_DISTANCE for *_, distance in pairs)


def test_a_chamfer_or_a_rim_makes_another_shape():
    """A box against the same box with its vertical edges chamfered 10 % of the short side (the
    library's least), a cylinder against the largest can with the smallest rims (4 mm wide,
    2-3 mm recesses): the features move part of the surface several hundredths of the box."""
    plain = shapes.extrude(box(-0.05, -0.03, 0.05, 0.03), 0.08, SPACING)
    chamfered = shapes.extrude(procedural.box_outline(0.1, 0.06, 0.006, False), 0.08, SPACING)
    cylinder = shapes.revolve(
        np.array([(0.0, 0.0), (0.052, 0.0), (0.052, 0.16), (0.0, 0.16)]), SPACING
    )
    rims = {
        "radius": 0.052, "height": 0.16, "foot_chamfer": 0.002, "rim_width": 0.004,
        "bottom_recess": 0.002, "top_recess": 0.003, "top_chamfer": 0.0015,
        "neck_radius": 0.052, "neck_height": 0.0, "bead_heights": [], "bead_depth": 0.002,
        "bead_half_width": 0.003,
    }  # fmt: skip
    rimmed = shapes.revolve(procedural.can_profile(rims), SPACING)
    assert scale_equivalent_pairs([plain, chamfered, cylinder, rimmed]) == []
    box_gap = shape_distance(shape_signature(plain), shape_signature(chamfered))
    rim_gap = shape_distance(shape_signature(cylinder), shape_signature(rimmed))
    assert box_gap > 3.0 * SCALE_EQUIVALENT_DISTANCE
    assert rim_gap > 1.3 * SCALE_EQUIVALENT_DISTANCE


def _configured_instances() -> int:
    """The most instances of a class any data or trial config uses."""
    counts = [
        load_config(REPO / "configs" / "data" / f"{name}.py").instances_per_class
        for name in ("paper", "small", "smoke")
    ]
    trials = load_config(REPO / "configs" / "trials" / "paper.py")
    counts += [
        1 + max(trials.target_instances),
        1 + max(trials.experience_instances),
        1 + max(trials.incremental_instances),
    ]
    return max(counts)


def test_the_procedural_library_has_no_two_objects_equal_up_to_scale():
    """The issue's test: every class at the configs' instance counts (library seed 0, the
    configs' point spacing), across classes too."""
    count = _configured_instances()
    objects = [make_procedural(c, i, 0, 0.005) for c in procedural_classes() for i in range(count)]
    pairs = scale_equivalent_pairs([obj.mesh for obj in objects])
    assert [(objects[i].object_id, objects[j].object_id, d) for i, j, d in pairs] == []


def test_generate_refuses_a_mesh_list_with_a_scaled_duplicate(tmp_path, capsys):
    mesh = make_procedural("mug", 0, 0, 0.005).mesh
    mesh.export(tmp_path / "mug.stl")
    stretched = mesh.copy()
    stretched.apply_scale([1.3, 1.0, 0.8])
    stretched.apply_transform(trimesh.transformations.rotation_matrix(np.pi, [0.0, 0.0, 1.0]))
    stretched.export(tmp_path / "tall_mug.obj")
    objects = f"box,{tmp_path / 'mug.stl'}:mug:m,{tmp_path / 'tall_mug.obj'}:mug:m"
    out = tmp_path / "data"
    code = main(
        ["--config", str(SMOKE), "--out", str(out), *TINY_FLAGS, f"--config.objects={objects}"]
    )
    err = capsys.readouterr().err
    assert code == 2
    message = err.splitlines()[-1]  # after the objects' progress bar
    assert message.startswith("error: ") and err.count("error: ") == 1, err
    assert "mug.stl" in message and "tall_mug.obj" in message
    assert "remove one, or list it once" in message
    assert not out.exists()
