"""Tests of the object library (render/objects): shapes, frames, samples, grasps, files, specs."""

from __future__ import annotations

import functools
import json
import os
import warnings
from pathlib import Path

import numpy as np
import pytest
import trimesh
from shapely.geometry import Polygon

import render.objects.procedural as procedural
from render.objects import (
    GRASP_MARGIN,
    MAX_GRASP_WIDTH,
    GraspAnnotation,
    MeshFileError,
    ObjectModel,
    ObjectSpecError,
    grasps_at_scale,
    load_mesh_file,
    make_procedural,
    parse_objects,
    procedural_classes,
    shapes,
)
from render.objects.spec import SpecItem, parse_spec

SPACING = 0.005
REQUIRED_CLASSES = {
    "can", "mug", "cup", "bottle", "bowl", "box", "clamp", "pitcher", "fruit", "tape", "jar",
}  # fmt: skip
CLASSES = procedural_classes()


@functools.cache
def built(class_name: str, instance: int, seed: int = 0) -> ObjectModel:
    """Each object is built once per test session (builders are pure)."""
    return make_procedural(class_name, instance, seed, SPACING)


def fingertips(grasp: GraspAnnotation) -> np.ndarray:
    """(2, 3) fingertip positions: origin -+ width/2 along the closing axis."""
    pose = grasp.T_obj_grasp
    return pose[:3, 3] + np.outer([-0.5, 0.5], grasp.width * pose[:3, 0])


# --------------------------------------------------------------------------- procedural shapes


def test_procedural_classes_are_sorted_and_cover_the_required_classes():
    assert list(CLASSES) == sorted(CLASSES)
    assert set(CLASSES) >= REQUIRED_CLASSES


@pytest.mark.parametrize("class_name", CLASSES)
@pytest.mark.parametrize("instance", [0, 1])
def test_every_class_builds_a_canonical_watertight_solid(class_name, instance):
    obj = built(class_name, instance)
    mesh = obj.mesh
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.volume > 0.0
    assert mesh.body_count == 1  # unions give one solid
    np.testing.assert_allclose(mesh.bounds.mean(axis=0), 0.0, atol=1e-6)
    assert mesh.edges_unique_length.max() <= 2.0 * SPACING + 1e-9
    assert 300 <= len(mesh.vertices) <= 20_000
    assert obj.object_id == f"{class_name}-{instance:03d}"
    assert obj.class_name == class_name
    assert obj.source == f"procedural:{class_name}:{instance}:0"
    assert obj.symmetry in ("cylindrical", "none")
    json.dumps(obj.params)  # serialisable as documented
    assert obj.surface_points.dtype == np.float32 and obj.surface_points.shape[1] == 3
    assert obj.surface_normals.shape == obj.surface_points.shape
    np.testing.assert_allclose(np.linalg.norm(obj.surface_normals, axis=1), 1.0, atol=1e-5)


def test_genus_of_ring_shapes_is_one():
    # a tape roll and a mug (handle) are solids with one hole: Euler number 0
    assert built("tape", 0).mesh.euler_number == 0
    assert built("mug", 0).mesh.euler_number == 0
    assert built("can", 0).mesh.euler_number == 2


@pytest.mark.parametrize("class_name", CLASSES)
def test_instance_sizes_are_ycb_like(class_name):
    for instance in range(5):
        largest = built(class_name, instance).mesh.extents.max()
        assert 0.04 <= largest <= 0.25, (class_name, instance, largest)


def test_symmetry_labels():
    for name in ("can", "cup", "bottle", "bowl", "jar", "tape"):
        assert built(name, 0).symmetry == "cylindrical"
    for name in ("box", "fruit", "mug", "pitcher", "clamp"):
        assert built(name, 0).symmetry == "none"


def test_bodies_of_revolution_are_round_about_z():
    # independent check of the z axis as symmetry axis: the radius of vertices at the widest
    # height of a can is the same in every direction
    mesh = built("can", 3).mesh
    radius = np.hypot(mesh.vertices[:, 0], mesh.vertices[:, 1])
    assert radius.max() - np.percentile(radius, 75) < 1e-9
    np.testing.assert_allclose(mesh.extents[0], mesh.extents[1], rtol=1e-3)


def test_make_procedural_is_deterministic_and_instances_differ():
    for name in ("mug", "fruit", "clamp"):
        a = make_procedural(name, 2, 7, SPACING)
        b = make_procedural(name, 2, 7, SPACING)
        np.testing.assert_array_equal(a.mesh.vertices, b.mesh.vertices)
        np.testing.assert_array_equal(a.mesh.faces, b.mesh.faces)
        np.testing.assert_array_equal(a.surface_points, b.surface_points)
        assert [g.width for g in a.grasps] == [g.width for g in b.grasps]
        assert a.params == b.params
        other_instance = make_procedural(name, 3, 7, SPACING)
        other_seed = make_procedural(name, 2, 8, SPACING)
        for other in (other_instance, other_seed):
            assert other.params != a.params
            assert not np.allclose(other.mesh.extents, a.mesh.extents, atol=1e-4)


def test_make_procedural_rejects_bad_arguments():
    with pytest.raises(ObjectSpecError, match=r"valid classes: .*can.*mug"):
        make_procedural("teapot", 0, 0)
    with pytest.raises(ValueError, match="non-negative"):
        make_procedural("can", -1, 0)
    with pytest.raises(ValueError, match="positive"):
        make_procedural("can", 0, 0, point_spacing=0.0)


def test_can_volume_matches_pappus_on_its_profile():
    """Pappus: a body of revolution has volume 2 pi A r_c (A, r_c: area and centroid radius of
    its profile). The mesh's rings are inscribed polygons of n = 2 pi r / spacing sides, whose
    area is 1 - (2 pi / n)^2 / 6 of the circle's: 0.3 % for the smallest ring (r = 2 cm at
    3.5 mm), so 0.5 % bounds the difference."""
    for instance in range(8):
        obj = built("can", instance)
        profile = procedural.can_profile(obj.params)
        section = Polygon(profile)
        expected = 2.0 * np.pi * section.area * section.centroid.x
        assert obj.mesh.volume == pytest.approx(expected, rel=0.005)
        # every can has a neck taper or beads, and rims: never a plain cylinder
        assert obj.params["neck_height"] > 0.0 or obj.params["bead_heights"]
        assert obj.mesh.volume < 0.99 * np.pi * obj.params["radius"] ** 2 * obj.params["height"]


def test_tape_volume_matches_pappus_on_its_section():
    """Pappus on the roll's section (core and tape), see the can's test for the tolerance."""
    for instance in range(3):
        p = built("tape", instance).params
        section = Polygon(procedural.tape_profile(p))
        expected = 2.0 * np.pi * section.area * section.centroid.x
        assert built("tape", instance).mesh.volume == pytest.approx(expected, rel=0.005)


def test_box_matches_its_dimensions_and_can_be_grasped_from_above():
    """Volume against the solids' formulas: the body is a frustum of similar cross-sections
    (scale 1 at the base to `taper` at its top), volume A_base h (1 + t + t^2) / 3, and the lid a
    prism on it. The mesh's outlines are the resampled shapely outlines (rounded corners as
    chords of 15-degree arcs, which resampling keeps within 0.1 % of the area)."""
    lids = tapers = 0
    for instance in range(8):
        obj = built("box", instance)
        p = obj.params
        np.testing.assert_allclose(
            obj.mesh.extents, [p["size_x"], p["size_y"], p["size_z"]], atol=1e-9
        )
        t, grow, corner = p["taper"], p["lid_overhang"], p["corner"]
        base = procedural.box_outline(p["base_x"], p["base_y"], corner / t, p["rounded"]).area
        body = base * (p["size_z"] - p["lid_height"]) * (1.0 + t + t * t) / 3.0
        lid = procedural.box_outline(
            t * p["base_x"] + 2 * grow, t * p["base_y"] + 2 * grow, corner + grow, p["rounded"]
        ).area
        assert obj.mesh.volume == pytest.approx(body + lid * p["lid_height"], rel=1e-3)
        assert obj.mesh.volume < 0.99 * p["size_x"] * p["size_y"] * p["size_z"]  # never a cuboid
        assert any(g.kind == "top" and g.width <= MAX_GRASP_WIDTH for g in obj.grasps)
        lids += p["lid_height"] > 0.0
        tapers += t < 1.0
    assert 0 < lids < 8 and 0 < tapers < 8  # both variants of each feature were checked


def test_mesh_vertices_are_spread_evenly():
    # area per vertex is close to mesh_spacing**2 (no dense fans), and the same on the top and
    # the side of a can
    for name in ("box", "bowl", "fruit", "clamp"):
        obj = built(name, 0)
        per_vertex = obj.mesh.area / len(obj.mesh.vertices) / obj.params["mesh_spacing"] ** 2
        assert 0.6 <= per_vertex <= 1.4, (name, per_vertex)
    mesh = built("can", 1).mesh
    vertex_normals = mesh.vertex_normals
    top = vertex_normals[:, 2] > 0.99
    side = np.abs(vertex_normals[:, 2]) < 0.01
    top_area = mesh.area_faces[mesh.face_normals[:, 2] > 0.99].sum()
    side_area = mesh.area_faces[np.abs(mesh.face_normals[:, 2]) < 0.1].sum()  # faces zigzag
    assert (top.sum() / top_area) / (side.sum() / side_area) == pytest.approx(1.0, abs=0.3)


def test_extrude_falls_back_to_exact_triangulation(monkeypatch):
    # force the fallback path of the cap triangulation: still a closed prism of the right volume
    monkeypatch.setattr(shapes, "_covers_exactly", lambda *args: False)
    from shapely.geometry import Polygon

    outline = Polygon(
        [(0, 0), (0.1, 0), (0.1, 0.05), (0.06, 0.05), (0.05, 0.01), (0.04, 0.05), (0, 0.05)]
    )
    prism = shapes.extrude(outline, 0.02, SPACING)
    assert prism.is_watertight and prism.volume == pytest.approx(outline.area * 0.02, rel=1e-9)


# --------------------------------------------------------------------------- surface samples


def test_surface_points_lie_on_the_surface_with_outward_normals():
    # independent check by open3d's signed distance (negative inside the closed mesh)
    o3d = pytest.importorskip("open3d")
    obj = built("mug", 1)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(obj.mesh.vertices.astype(np.float32)),
        o3d.core.Tensor(obj.mesh.faces.astype(np.uint32)),
    )

    def signed_distance(points: np.ndarray) -> np.ndarray:
        return scene.compute_signed_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()

    points, normals = obj.surface_points, obj.surface_normals
    assert np.abs(signed_distance(points)).max() < 1e-5
    step = 0.5e-3
    assert (signed_distance(points + step * normals) > 0).mean() > 0.98
    assert (signed_distance(points - step * normals) < 0).mean() > 0.98


def test_surface_points_are_evenly_spaced():
    obj = built("bottle", 0)
    points = obj.surface_points
    distances, _ = trimesh.points.PointCloud(points).kdtree.query(points, k=2)
    nearest = distances[:, 1]
    assert np.percentile(nearest, 1) >= 0.7 * SPACING  # no clumps (Poisson-disk radius 0.8)
    assert np.median(nearest) <= 1.3 * SPACING  # no holes
    per_area = len(points) / obj.mesh.area * SPACING**2
    assert 0.6 <= per_area <= 1.2


def test_greedy_independent_set_matches_the_sequential_greedy_pass():
    from render.objects.surface import greedy_independent_set

    rng = np.random.default_rng(5)
    points = rng.random((400, 2))
    pairs = trimesh.points.PointCloud(np.column_stack([points, np.zeros(400)])).kdtree
    pairs = pairs.query_pairs(0.06, output_type="ndarray")
    priority = rng.permutation(400)
    neighbours = {i: set() for i in range(400)}
    for i, j in pairs:
        neighbours[i].add(j)
        neighbours[j].add(i)
    expected = np.zeros(400, dtype=bool)
    for i in np.argsort(-priority):  # highest priority first, drop neighbours of kept points
        if not any(expected[j] for j in neighbours[i]):
            expected[i] = True
    np.testing.assert_array_equal(greedy_independent_set(400, pairs, priority), expected)


def test_surface_point_density_is_uniform_on_top_and_side_of_a_can():
    obj = built("can", 1)
    mesh, normals = obj.mesh, obj.surface_normals
    top_faces = mesh.face_normals[:, 2] > 0.9
    side_faces = np.abs(mesh.face_normals[:, 2]) < 0.1
    top = (normals[:, 2] > 0.9).sum() / mesh.area_faces[top_faces].sum()
    side = (np.abs(normals[:, 2]) < 0.1).sum() / mesh.area_faces[side_faces].sum()
    assert top / side == pytest.approx(1.0, abs=0.25)


def test_surface_point_density_is_the_same_on_both_sides_of_a_thin_cup_wall():
    obj = built("cup", 0)
    mesh = obj.mesh

    def radial(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        r = np.maximum(np.hypot(points[:, 0], points[:, 1]), 1e-9)
        return (normals[:, 0] * points[:, 0] + normals[:, 1] * points[:, 1]) / r

    face_radial = radial(mesh.triangles_center, mesh.face_normals)
    point_radial = radial(obj.surface_points, obj.surface_normals)
    outer = (point_radial > 0.8).sum() / mesh.area_faces[face_radial > 0.8].sum()
    inner = (point_radial < -0.8).sum() / mesh.area_faces[face_radial < -0.8].sum()
    assert inner / outer == pytest.approx(1.0, abs=0.25)


# --------------------------------------------------------------------------- grasps


@pytest.mark.parametrize("class_name", CLASSES)
def test_grasps_are_proper_fit_the_gripper_and_include_a_top_grasp(class_name):
    for instance in range(3):
        grasps = built(class_name, instance).grasps
        assert any(g.kind == "top" for g in grasps), (class_name, instance)
        for grasp in grasps:
            rotation = grasp.T_obj_grasp[:3, :3]
            np.testing.assert_allclose(rotation.T @ rotation, np.eye(3), atol=1e-9)
            assert np.linalg.det(rotation) == pytest.approx(1.0, abs=1e-9)
            np.testing.assert_allclose(np.abs(rotation).max(axis=0), 1.0, atol=1e-9)  # axis-aligned
            assert GRASP_MARGIN < grasp.width <= MAX_GRASP_WIDTH
            assert grasp.kind in ("top", "side", "handle")
            if grasp.kind == "top":
                np.testing.assert_allclose(rotation[:, 2], [0.0, 0.0, -1.0], atol=1e-9)
            if grasp.kind == "side":
                assert abs(rotation[2, 2]) < 1e-9  # horizontal approach


@pytest.mark.parametrize("class_name", ["can", "box"])
def test_fingertips_of_simple_shapes_are_next_to_the_surface(class_name):
    for instance in range(4):
        obj = built(class_name, instance)
        kinds = {g.kind for g in obj.grasps}
        assert {"top", "side"} <= kinds
        for grasp in obj.grasps:
            tips = fingertips(grasp)
            _, distance, _ = obj.mesh.nearest.on_surface(tips)
            assert distance.max() < 0.015
            assert not obj.mesh.contains(tips).any()
            # the closing line passes through the object between the fingertips
            between = tips[0] + np.linspace(0.1, 0.9, 9)[:, None] * (tips[1] - tips[0])
            assert obj.mesh.contains(between).any()


def test_side_grasp_width_is_the_diameter_plus_margin():
    obj = built("can", 0)
    side = [g for g in obj.grasps if g.kind == "side"]
    assert side
    for grasp in side:
        assert grasp.width == pytest.approx(2.0 * obj.params["radius"] + GRASP_MARGIN, abs=1.5e-3)
        np.testing.assert_allclose(grasp.T_obj_grasp[:3, 3], 0.0, atol=1.5e-3)  # at mid height


def test_mug_and_pitcher_have_handle_grasps_on_the_handle():
    for name in ("mug", "pitcher"):
        for instance in range(2):
            obj = built(name, instance)
            handles = [g for g in obj.grasps if g.kind == "handle"]
            assert handles, (name, instance)
            # the body's half extent along y (no handle or spout there) is its largest radius
            body_max_x = obj.params["canonical_offset"][0] + 0.5 * obj.mesh.extents[1]
            for grasp in handles:
                origin = grasp.T_obj_grasp[:3, 3]
                assert origin[0] > body_max_x  # out on the handle (+x), not on the body
                assert grasp.width < 2.0 * obj.params["handle_half_width"] + GRASP_MARGIN + 3e-3
                _, distance, _ = obj.mesh.nearest.on_surface(fingertips(grasp))
                assert distance.max() < 0.01


def test_bowl_top_grasp_pinches_the_rim_wall():
    for instance in range(3):
        obj = built("bowl", instance)
        p = obj.params
        top = [g for g in obj.grasps if g.kind == "top"]
        assert top
        axis = np.array(p["canonical_offset"][:2])
        for grasp in top:
            tips = fingertips(grasp)
            radius = np.linalg.norm(tips[:, :2] - axis, axis=1)
            assert radius.min() < p["rim_radius"] - p["wall_thickness"]  # one finger inside
            assert radius.max() > p["rim_radius"]  # one outside
            assert grasp.width < 0.04


def test_grasps_at_scale_matches_the_scaled_box():
    # a straight box (no taper, no lid): grasps at its centre span its whole extent
    obj = next(
        built("box", i)
        for i in range(10)
        if built("box", i).params["taper"] == 1.0 and built("box", i).params["lid_height"] == 0.0
    )
    scale = np.array([1.3, 0.8, 1.5])
    scaled = grasps_at_scale(obj.grasps, scale)
    assert len(scaled) == len(obj.grasps)
    extents = obj.mesh.extents * scale
    for before, after in zip(obj.grasps, scaled, strict=True):
        np.testing.assert_allclose(after.T_obj_grasp[:3, :3], before.T_obj_grasp[:3, :3])
        np.testing.assert_allclose(after.T_obj_grasp[:3, 3], before.T_obj_grasp[:3, 3] * scale)
        closing_axis = int(np.argmax(np.abs(before.T_obj_grasp[:3, 0])))
        # independent answer: the scaled box's side length along the closing axis plus margin
        assert after.width == pytest.approx(extents[closing_axis] + GRASP_MARGIN, abs=1.5e-3)
        assert after.kind == before.kind
    assert grasps_at_scale(obj.grasps, np.ones(3))[0].width == pytest.approx(obj.grasps[0].width)
    with pytest.raises(ValueError):
        grasps_at_scale(obj.grasps, np.array([1.0, 0.0, 1.0]))


def test_grasp_annotation_rejects_improper_rotations():
    mirror = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(ValueError, match="proper"):
        GraspAnnotation(T_obj_grasp=mirror, width=0.05, kind="top")
    with pytest.raises(ValueError, match="kind"):
        GraspAnnotation(T_obj_grasp=np.eye(4), width=0.05, kind="pinch")


# --------------------------------------------------------------------------- mesh files


def spec_conformant_export(mesh: trimesh.Trimesh, path: Path) -> None:
    """Write `mesh` (z up) to `path`; glTF files get +Y up, as their specification requires."""
    mesh = mesh.copy()
    if path.suffix in (".glb", ".gltf"):
        mesh.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2.0, [1.0, 0.0, 0.0]))
    mesh.export(path)


@pytest.mark.parametrize("extension", ["obj", "stl", "ply", "glb"])
def test_mesh_file_round_trip_keeps_extents(tmp_path, extension):
    source = built("mug", 0)
    path = tmp_path / f"my mug.{extension}"
    spec_conformant_export(source.mesh, path)
    obj = load_mesh_file(path, "mug")
    np.testing.assert_allclose(obj.mesh.extents, source.mesh.extents, atol=1e-4)
    np.testing.assert_allclose(obj.mesh.bounds.mean(axis=0), 0.0, atol=1e-6)
    assert obj.mesh.is_watertight and obj.mesh.volume == pytest.approx(source.mesh.volume, rel=1e-3)
    assert obj.object_id == "file-my_mug"
    assert obj.class_name == "mug" and obj.symmetry == "none"
    assert obj.source == str(path.resolve()) and os.path.isabs(obj.source)
    assert obj.params["units"] == "m"
    assert len(obj.surface_points) > 500
    assert obj.grasps and all(g.width <= MAX_GRASP_WIDTH for g in obj.grasps)
    assert any(g.kind == "top" for g in obj.grasps)


def test_mesh_file_in_millimetres_is_detected(tmp_path):
    """A 245 mm bottle can only be millimetres (245 cm, 245 m are no graspable objects)."""
    source = built("bottle", 0)
    assert 0.1 < source.mesh.extents.max() < 1.0
    path = tmp_path / "bottle_mm.stl"
    source.mesh.copy().apply_scale(1000.0).export(path)
    obj = load_mesh_file(path, "bottle")
    assert obj.params["units"] == "mm"
    np.testing.assert_allclose(obj.mesh.extents, source.mesh.extents, atol=1e-4)


@pytest.mark.parametrize(
    ("extent", "readings"),
    [(79.3, "0.0793 m in mm or 0.793 m in cm"), (10.0, "0.01 m in mm or 0.1 m in cm")],
)
def test_a_mesh_size_that_fits_two_units_must_be_named(tmp_path, extent, readings):
    """79 file units are a 7.9 cm can in mm or a 79 cm one in cm; 10 units a 1 cm or 10 cm box
    (a 10 cm box in centimetres used to be read as a 1 cm one)."""
    path = tmp_path / "thing.stl"
    trimesh.creation.box(extents=[extent, extent / 2, extent / 3]).export(path)
    with pytest.raises(MeshFileError) as error:
        load_mesh_file(path, "thing")
    message = str(error.value)
    assert "thing.stl" in message and "ambiguous" in message and readings in message
    assert "PATH:CLASS:UNIT" in message


def test_mesh_file_in_millimetres_named(tmp_path):
    source = built("can", 2)
    path = tmp_path / "can_mm.stl"
    source.mesh.copy().apply_scale(1000.0).export(path)
    obj = load_mesh_file(path, "can", units="mm")
    assert obj.params["units"] == "mm"
    np.testing.assert_allclose(obj.mesh.extents, source.mesh.extents, atol=1e-4)
    # generic grasps of a can-like file: side grasps across the diameter
    side = [g for g in obj.grasps if g.kind == "side"]
    assert side and side[0].width == pytest.approx(source.mesh.extents[0] + GRASP_MARGIN, abs=2e-3)


def test_mesh_file_explicit_units(tmp_path):
    path = tmp_path / "box_cm.obj"
    trimesh.creation.box(extents=[5.0, 8.0, 12.0]).export(path)
    obj = load_mesh_file(path, "box", units="cm")
    np.testing.assert_allclose(obj.mesh.extents, [0.05, 0.08, 0.12], atol=1e-9)
    assert obj.mesh.edges_unique_length.max() <= 2.0 * SPACING + 1e-9  # long edges bisected
    assert obj.mesh.is_watertight


def test_mesh_file_with_implausible_size_is_rejected(tmp_path):
    path = tmp_path / "huge.obj"
    trimesh.creation.box(extents=[3000.0, 3000.0, 5000.0]).export(path)
    with pytest.raises(MeshFileError, match=r"huge\.obj.*units"):
        load_mesh_file(path, "thing")


def test_open_mesh_file_warns_but_loads(tmp_path):
    mesh = built("can", 0).mesh.copy()
    mesh.update_faces(np.arange(len(mesh.faces)) > 10)
    path = tmp_path / "scan.ply"
    mesh.export(path)
    with pytest.warns(UserWarning, match=r"scan\.ply.*not watertight"):
        obj = load_mesh_file(path, "can")
    assert len(obj.mesh.faces) > 0


def test_mesh_file_scene_transforms_are_applied(tmp_path):
    scene = trimesh.Scene()
    scene.add_geometry(trimesh.creation.box(extents=[0.02, 0.02, 0.02]), transform=np.eye(4))
    shifted = trimesh.transformations.translation_matrix([0.0, 0.0, 0.1])
    scene.add_geometry(trimesh.creation.box(extents=[0.02, 0.02, 0.02]), transform=shifted)
    path = tmp_path / "two.obj"
    scene.export(path)
    obj = load_mesh_file(path, "pair")
    np.testing.assert_allclose(obj.mesh.extents, [0.02, 0.02, 0.12], atol=1e-6)


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("empty.obj", b"", "no triangle faces"),
        ("garbage.stl", bytes(range(256)) * 7, "garbage.stl"),
        ("garbage.ply", b"ply\nformat nonsense\x00\x01\x02" * 40, "garbage.ply"),
        ("garbage.obj", b"\x00\xff\x13 not a mesh \x07" * 50, "garbage.obj"),
        ("mesh.xyz", b"0 0 0\n1 1 1\n", "unsupported extension"),
    ],
)
def test_bad_mesh_files_raise_errors_naming_the_file(tmp_path, name, content, message):
    path = tmp_path / name
    path.write_bytes(content)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(MeshFileError) as error:
            load_mesh_file(path, "thing")
    assert str(path) in str(error.value)
    assert message in str(error.value)


def test_missing_and_flat_mesh_files_raise_errors(tmp_path):
    missing = tmp_path / "nowhere" / "drill.obj"
    with pytest.raises(MeshFileError, match="not found") as error:
        load_mesh_file(missing, "drill")
    assert str(missing) in str(error.value)
    flat = tmp_path / "flat.obj"
    trimesh.Trimesh(
        [[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0.1, 0.1, 0]], [[0, 1, 2], [1, 3, 2]]
    ).export(flat)
    with pytest.raises(MeshFileError, match=r"flat\.obj.*degenerate"):
        load_mesh_file(flat, "sheet")


# --------------------------------------------------------------------------- spec parsing


def test_parse_objects_expands_classes_in_spec_order():
    objects = parse_objects(" can, mug,, ", instances_per_class=2, seed=0)
    assert [o.object_id for o in objects] == ["can-000", "can-001", "mug-000", "mug-001"]
    np.testing.assert_array_equal(objects[1].mesh.vertices, built("can", 1).mesh.vertices)


def test_parse_objects_loads_path_class_items_split_on_the_last_colon(tmp_path):
    folder = tmp_path / "odd:dir"
    folder.mkdir()
    path = folder / "drill.obj"
    built("bottle", 0).mesh.export(path)
    objects = parse_objects(f"box, {path}:power drill ,cup", instances_per_class=1, seed=3)
    assert [o.object_id for o in objects] == ["box-000", "file-drill", "cup-000"]
    assert objects[1].class_name == "power drill"
    assert objects[1].source == str(path.resolve())
    assert objects[0].source == "procedural:box:0:3"


def test_parse_objects_rejects_unknown_classes_listing_the_valid_ones():
    with pytest.raises(ObjectSpecError) as error:
        parse_objects("can,teapot", instances_per_class=1, seed=0)
    message = str(error.value)
    assert "teapot" in message and "PATH:CLASS" in message
    assert all(name in message for name in CLASSES)


def test_parse_objects_rejects_duplicates_and_empty_specs(tmp_path):
    with pytest.raises(ObjectSpecError, match="duplicate"):
        parse_objects("can,can", instances_per_class=1, seed=0)
    first, second = tmp_path / "a", tmp_path / "b"
    for folder in (first, second):
        folder.mkdir()
        built("can", 0).mesh.export(folder / "thing.stl")
    with pytest.raises(ObjectSpecError, match="file-thing"):
        parse_objects(
            f"{first / 'thing.stl'}:x,{second / 'thing.stl'}:y", instances_per_class=1, seed=0
        )
    with pytest.raises(ObjectSpecError, match="no objects"):
        parse_objects(" , ,", instances_per_class=1, seed=0)
    with pytest.raises(ObjectSpecError, match="positive"):
        parse_objects("can", instances_per_class=0, seed=0)
    with pytest.raises(ObjectSpecError, match="PATH:CLASS"):
        parse_objects("/data/drill.obj:", instances_per_class=1, seed=0)


def test_parse_spec_reads_a_unit_after_the_class(tmp_path):
    folder = tmp_path / "odd:dir"
    folder.mkdir()
    items = parse_spec(f"can, {folder}/a.obj:drill:CM, {folder}/b.obj:drill, /x/c.stl:m:mm")
    assert items == [
        SpecItem("can"),
        SpecItem(f"{folder}/a.obj", "drill", "cm"),
        SpecItem(f"{folder}/b.obj", "drill"),
        SpecItem("/x/c.stl", "m", "mm"),
    ]
    box = tmp_path / "box.obj"
    trimesh.creation.box(extents=[5.0, 8.0, 12.0]).export(box)
    (obj,) = parse_objects(f"{box}:box:cm", instances_per_class=1, seed=0)
    np.testing.assert_allclose(sorted(obj.mesh.extents), [0.05, 0.08, 0.12], atol=1e-9)


def test_parse_objects_reports_missing_files():
    with pytest.raises(MeshFileError, match=r"missing\.obj"):
        parse_objects("can,/no/such/dir/missing.obj:drill", instances_per_class=1, seed=0)
