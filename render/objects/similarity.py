"""Objects equal up to per-axis scale: the rule that no two objects of a dataset are the same
shape once each axis is scaled (docs/design.md section 4).

Training scales every view per axis, so two objects that differ only by a per-axis scale are one
training object, and views of them would be labelled negative pairs against each other. Each
object's canonical mesh is normalised per axis to the unit box [-1/2, 1/2]^3 (centred) and sampled
once (area-weighted, fixed seed); two objects are compared by a symmetric surface distance in units
of that box, minimised over the 24 axis-aligned rotations, so that a box lying on another face or a
user mesh exported in another orientation still matches.

Cost (about 4.5 s for the paper config's 110 objects on one core): pairs whose normalised areas or
volumes differ clearly, or whose distance fields on a coarse grid differ by more than the threshold
for every rotation (a lower bound of the distance), are never compared point by point; the others
get point-to-surface distances, searched on nearby faces, at the two rotations with the closest
fields.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from itertools import permutations, product

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from render.objects.model import ObjectModel, ObjectSpecError
from render.objects.surface import sample_surface_uniform

SAMPLE_COUNT = 512  # surface samples per object whose distances to the other surface count
_FIELD_SAMPLES = 8192  # denser samples that give the distance field
_GRID = 8  # the distance field's grid: _GRID^3 cell centres of the unit box
_NEAREST_CENTROIDS = 4  # faces searched for a point's closest surface point: the nearest by
_NEAREST_SAMPLES = 8  # centroid and those of the nearest dense samples (see surface_distances)
_KEEP_ROTATIONS = 2  # rotations with the closest fields that get surface distances
_EXACT_MARGIN = 0.03  # a searched distance below threshold + this is refined
_REFINED = 32  # of a refined distance's samples, those farthest off are searched wider
_WIDER = 16  # times more faces searched for them
_PRUNE_RELATIVE = 0.15  # normalised areas (volumes) differing by more than this never match
# `shape_distance` below this (unit-box units) is the same shape; `scale_equivalent_pairs`
# derives it.
SCALE_EQUIVALENT_DISTANCE = 0.015


def axis_rotations() -> np.ndarray:
    """(24, 3, 3) the rotations that map the coordinate axes onto each other (signed
    permutation matrices of determinant +1)."""
    rotations = []
    for order in permutations(range(3)):
        for signs in product((1.0, -1.0), repeat=3):
            matrix = np.zeros((3, 3))
            matrix[np.arange(3), order] = signs
            if np.linalg.det(matrix) > 0.0:
                rotations.append(matrix)
    return np.stack(rotations)


_ROTATIONS = axis_rotations()
_CELLS = np.arange(_GRID) - 0.5 * (_GRID - 1)  # cell centres in units of 1 / _GRID
_GRID_INTEGER = np.stack(np.meshgrid(_CELLS, _CELLS, _CELLS, indexing="ij"), -1).reshape(-1, 3)
_GRID_POINTS = _GRID_INTEGER / _GRID  # (_GRID^3, 3) cell centres, symmetric under _ROTATIONS


def _grid_permutations() -> np.ndarray:
    """(24, _GRID^3) for rotation R, the index of R^T x for each grid point x: a field f of b
    gives R b's field as f[perm[R]]."""
    index = {tuple(p): i for i, p in enumerate((2 * _GRID_INTEGER).astype(int))}
    return np.array(
        [[index[tuple(p)] for p in (2 * _GRID_INTEGER @ r).astype(int)] for r in _ROTATIONS]
    )


_GRID_PERMUTATIONS = _grid_permutations()


@dataclass(frozen=True)
class ShapeSignature:
    """An object's per-axis normalised shape (unit-box units)."""

    triangles: np.ndarray  # (F, 3, 3) the normalised mesh's triangles
    centroids: cKDTree  # over the triangles' centroids
    dense: cKDTree  # over _FIELD_SAMPLES area-weighted samples of the normalised surface
    dense_faces: np.ndarray  # (_FIELD_SAMPLES,) the face of each dense sample
    points: np.ndarray  # (SAMPLE_COUNT, 3) area-weighted samples of the normalised surface
    field: np.ndarray  # (_GRID^3,) distance from each grid point to the surface (dense samples)
    coverage: float  # largest distance from `points` to the dense samples: the field's error
    area: float  # surface area of the normalised mesh
    volume: float | None  # its enclosed volume; None if it is not watertight


def normalised_mesh(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """`mesh` translated and scaled per axis so that its bounding box is [-1/2, 1/2]^3 (an axis
    along which it is flat stays flat)."""
    low, high = mesh.bounds
    extent = np.where(high - low > 0.0, high - low, 1.0)
    vertices = (np.asarray(mesh.vertices, dtype=np.float64) - 0.5 * (low + high)) / extent
    return trimesh.Trimesh(vertices=vertices, faces=np.asarray(mesh.faces), process=False)


def shape_signature(mesh: trimesh.Trimesh) -> ShapeSignature:
    """The signature of a mesh (any frame, any unit): a pure function of the mesh."""
    unit = normalised_mesh(mesh)
    rng = np.random.default_rng(0)
    points, _ = sample_surface_uniform(unit, SAMPLE_COUNT, rng)
    dense_points, dense_faces = sample_surface_uniform(unit, _FIELD_SAMPLES, rng)
    dense = cKDTree(dense_points)
    triangles = np.asarray(unit.triangles)
    return ShapeSignature(
        triangles=triangles,
        centroids=cKDTree(triangles.mean(axis=1)),
        dense=dense,
        dense_faces=dense_faces,
        points=points,
        field=dense.query(_GRID_POINTS)[0],
        coverage=float(dense.query(points)[0].max()),
        area=float(unit.area),
        volume=float(abs(unit.volume)) if unit.is_watertight else None,
    )


def _relative_gap(a: float, b: float) -> float:
    return abs(a - b) / max(a, b)


def clearly_different(a: ShapeSignature, b: ShapeSignature) -> bool:
    """Whether the normalised areas or volumes differ by more than `_PRUNE_RELATIVE`: neither
    changes under per-axis scale or the 24 rotations, so such shapes are far apart."""
    if _relative_gap(a.area, b.area) > _PRUNE_RELATIVE:
        return True
    return (
        a.volume is not None
        and b.volume is not None
        and _relative_gap(a.volume, b.volume) > _PRUNE_RELATIVE
    )


def _field_error(field: np.ndarray, coverage: float) -> np.ndarray:
    """Upper bound of how far a sampled distance field lies above the exact one: where the surface
    is locally flat, a grid point at distance d from its closest surface point q has a sample
    within `coverage` of q in the tangent plane, at most sqrt(d^2 + coverage^2) away; and
    d >= field - coverage."""
    exact_low = np.maximum(field - coverage, 0.0)
    return np.sqrt(exact_low**2 + coverage**2) - exact_low


def field_bounds(a: ShapeSignature, others: Sequence[ShapeSignature]) -> np.ndarray:
    """(len(others), 24) for each other b and rotation R, a lower bound of the largest distance
    between a's and R b's surfaces: distance fields are 1-Lipschitz, so they differ nowhere by
    more than the surfaces' Hausdorff distance; the sampled fields' errors are taken off."""
    fields = np.stack([b.field for b in others])[:, _GRID_PERMUTATIONS]  # (n, 24, cells)
    errors = np.stack([_field_error(b.field, b.coverage) for b in others])[:, _GRID_PERMUTATIONS]
    slack = errors + _field_error(a.field, a.coverage)
    return (np.abs(fields - a.field) - slack).max(axis=2)


def surface_distances(points: np.ndarray, signature: ShapeSignature, widen: int = 1) -> np.ndarray:
    """(N,) distances from `points` (N, 3) to the normalised surface, searched on the faces with
    the nearest centroids (small faces) and the faces of the nearest dense samples (large or,
    after per-axis normalisation, elongated faces, whose centroids can lie far from the closest
    point), `widen` times as many of each. Exact when the closest face is among them, and never
    below the exact distance."""
    k = min(widen * _NEAREST_CENTROIDS, len(signature.triangles))
    _, by_centroid = signature.centroids.query(points, k=k)
    _, by_sample = signature.dense.query(points, k=widen * _NEAREST_SAMPLES)
    faces = np.hstack(
        [np.asarray(by_centroid).reshape(len(points), k), signature.dense_faces[by_sample]]
    )
    repeated = np.repeat(points, faces.shape[1], axis=0)
    closest = trimesh.triangles.closest_point(signature.triangles[faces.ravel()], repeated)
    gaps = np.linalg.norm(closest - repeated, axis=1)
    return gaps.reshape(faces.shape).min(axis=1)


def refined_surface_distances(points: np.ndarray, signature: ShapeSignature) -> np.ndarray:
    """`surface_distances` with the `_REFINED` largest searched again on `_WIDER` times as many
    faces: still an upper bound of the exact distances, tight where the largest are."""
    distances = surface_distances(points, signature)
    largest = np.argsort(distances)[-_REFINED:]
    distances[largest] = surface_distances(points[largest], signature, widen=_WIDER)
    return distances


def rotated_distance(
    a: ShapeSignature, b: ShapeSignature, rotation: np.ndarray, refine: bool = False
) -> float:
    """Symmetric surface distance of a and R b: the mean of the distances from a's samples to
    R b's surface and from R b's samples to a's, averaged, plus the larger of the two maxima (so
    that a feature on a small part of the surface, a rim or a chamfer, counts). Unit-box units.
    From `surface_distances`, or `refined_surface_distances` if `refine`."""
    distances = refined_surface_distances if refine else surface_distances
    to_b = distances(a.points @ rotation, b)  # R^T a against b
    to_a = distances(b.points @ rotation.T, a)  # R b against a
    return float(0.5 * (to_b.mean() + to_a.mean()) + max(to_b.max(), to_a.max()))


def shape_distance(
    a: ShapeSignature,
    b: ShapeSignature,
    threshold: float = np.inf,
    bounds: np.ndarray | None = None,
) -> float:
    """`rotated_distance` minimised over the rotations, searched from the closest distance
    fields on (the rotation that matches has fields equal up to their error), at most
    `_KEEP_ROTATIONS` of them. With a finite `threshold`, the search stops at a distance below
    it and skips rotations whose field bound is above it (their distance is, too); a searched
    distance (an upper bound) below threshold + `_EXACT_MARGIN` is refined (the search
    overestimates single distances by up to about 0.013 for points 0.005 off the surface).
    `bounds`: the pair's (24,) `field_bounds`, where the caller has them already. Returns the
    smallest distance found (inf if every rotation's field bound is above `threshold`)."""
    if bounds is None:
        bounds = field_bounds(a, [b])[0]
    best = np.inf
    for r in np.argsort(bounds, kind="stable")[:_KEEP_ROTATIONS]:
        if bounds[r] > threshold:
            break
        distance = rotated_distance(a, b, _ROTATIONS[r])
        if distance < threshold + _EXACT_MARGIN:
            distance = rotated_distance(a, b, _ROTATIONS[r], refine=True)
        best = min(best, distance)
        if best < threshold:
            break
    return float(best)


def scale_equivalent_pairs(
    meshes: Sequence[trimesh.Trimesh], threshold: float = SCALE_EQUIVALENT_DISTANCE
) -> list[tuple[int, int, float]]:
    """The pairs (i, j, distance), i < j, of meshes equal up to per-axis scale and an
    axis-aligned rotation: `shape_distance` below `threshold`.

    The threshold, 0.015 of the unit box, lies between what re-meshing gives and what the
    smallest distinguishing features give. A per-axis scaled (and rotated) copy of a mesh has the
    same surface: it measures 0.0003 at most (the face search's error). Re-meshed at another
    spacing, only the chords of curved surfaces move (sagitta spacing^2 / (8 r)): the procedural
    classes re-meshed at 1.4 times the spacing measure 0.006 at most, at 2.4 times up to 0.016
    (mug handles). A feature of a few millimetres moves part of the surface by its size over the
    extent: a box against the same box with its edges chamfered by 10 % of its short side (the
    library's least) measures 0.053, a cylinder against the largest can with the smallest rims
    (4 mm wide, 2-3 mm recesses) 0.024, and the closest two instances of any class (library
    seed 0, instances 0-9) 0.019 (docs/design.md section 4).

    Args:
        meshes: canonical meshes (metres or any unit: only shape counts).
        threshold: largest distance that counts as the same shape.

    Returns:
        the equivalent pairs in increasing (i, j).
    """
    signatures = [shape_signature(mesh) for mesh in meshes]
    pairs = []
    for i, a in enumerate(signatures[:-1]):
        others = signatures[i + 1 :]
        bounds = field_bounds(a, others)
        for offset, b in enumerate(others):
            if bounds[offset].min() > threshold or clearly_different(a, b):
                continue
            distance = shape_distance(a, b, threshold, bounds[offset])
            if distance < threshold:
                pairs.append((i, i + 1 + offset, distance))
    return pairs


def check_distinct_shapes(objects: Sequence[ObjectModel]) -> None:
    """Refuse a dataset with two objects equal up to per-axis scale (`scale_equivalent_pairs`).

    Raises:
        ObjectSpecError: naming both objects of each such pair (up to three), their distance and
            the fix.
    """
    pairs = scale_equivalent_pairs([obj.mesh for obj in objects])
    if not pairs:
        return
    named = "; ".join(
        f"{objects[i].object_id} ({objects[i].source}) and {objects[j].object_id} "
        f"({objects[j].source}) at distance {distance:.4f}"
        for i, j, distance in pairs[:3]
    )
    more = f" (and {len(pairs) - 3} more pairs)" if len(pairs) > 3 else ""
    raise ObjectSpecError(
        f"objects equal up to per-axis scale: {named}{more} (surface distance in units of the "
        f"per-axis normalised box, below {SCALE_EQUIVALENT_DISTANCE}); training scales every "
        "axis, so their views would be labelled negatives of each other: remove one, or list it "
        "once"
    )
