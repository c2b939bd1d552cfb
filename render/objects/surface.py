"""Mesh clean-up, the canonical object frame, and evenly spaced surface samples.

All functions are pure: the same inputs (and seed) give the same outputs. Units are metres.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import trimesh
from scipy.spatial import cKDTree

Seed = int | Sequence[int]

# Two candidate samples closer than the disk radius only exclude each other when their normals are
# within 120 degrees, so that the two sides of a thin wall (a cup's, opposite normals) are sampled
# independently, while points across a sharp edge (90 degrees) still keep their distance.
_CONFLICT_MIN_NORMAL_DOT = -0.5


def clean_mesh(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """A copy of `mesh` with duplicate vertices merged, degenerate and duplicate faces removed,
    unreferenced vertices dropped and face winding made consistent and outward (per body)."""
    cleaned = trimesh.Trimesh(
        vertices=np.asarray(mesh.vertices, dtype=np.float64),
        faces=np.asarray(mesh.faces, dtype=np.int64),
        process=True,
    )
    cleaned.update_faces(cleaned.nondegenerate_faces())
    cleaned.update_faces(cleaned.unique_faces())
    cleaned.remove_unreferenced_vertices()
    cleaned.fix_normals(multibody=True)
    return cleaned


def limit_edge_length(mesh: trimesh.Trimesh, max_edge: float) -> trimesh.Trimesh:
    """`mesh` with every edge longer than `max_edge` (metres) bisected at a shared midpoint.

    Watertight meshes stay watertight (trimesh's `subdivide_to_size` splits each long edge once
    for both faces). Returns `mesh` itself when no edge is too long.
    """
    if len(mesh.edges_unique) == 0 or mesh.edges_unique_length.max() <= max_edge:
        return mesh
    vertices, faces = trimesh.remesh.subdivide_to_size(
        mesh.vertices, mesh.faces, max_edge=max_edge, max_iter=16
    )
    refined = trimesh.Trimesh(vertices=vertices, faces=faces, process=True)
    refined.fix_normals(multibody=True)
    return refined


def to_canonical(
    mesh: trimesh.Trimesh, max_edge: float | None = None
) -> tuple[trimesh.Trimesh, np.ndarray]:
    """Clean `mesh`, cap its edge length and translate its bounding-box centre to the origin.

    Args:
        mesh: mesh in metres with z already up.
        max_edge: longest edge allowed in metres (None: leave the triangulation alone).

    Returns:
        (canonical mesh, (3,) float64 offset) with canonical = original + offset.
    """
    canonical = clean_mesh(mesh)
    if max_edge is not None:
        canonical = limit_edge_length(canonical, max_edge)
    offset = -canonical.bounds.mean(axis=0)
    canonical.apply_translation(offset)
    return canonical, offset


def sample_surface_uniform(
    mesh: trimesh.Trimesh, count: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """`count` independent points uniform over the surface area of `mesh`.

    Returns:
        ((count, 3) float64 points in the mesh frame, (count,) int64 index of each point's face).
    """
    cumulative = np.cumsum(mesh.area_faces)
    face = np.searchsorted(cumulative, rng.random(count) * cumulative[-1], side="right")
    face = np.minimum(face, len(cumulative) - 1)
    u, v = rng.random((2, count))
    outside = u + v > 1.0
    u[outside], v[outside] = 1.0 - u[outside], 1.0 - v[outside]
    triangles = mesh.triangles[face]
    points = (
        triangles[:, 0]
        + u[:, None] * (triangles[:, 1] - triangles[:, 0])
        + v[:, None] * (triangles[:, 2] - triangles[:, 0])
    )
    return points, face.astype(np.int64)


def greedy_independent_set(count: int, pairs: np.ndarray, priority: np.ndarray) -> np.ndarray:
    """The points a greedy pass in decreasing `priority` keeps when each kept point removes its
    conflicting neighbours (random sequential adsorption), computed in vectorised rounds.

    A point is kept in a round when no undecided neighbour has a higher priority; this gives
    exactly the sequential greedy result, in O(log count) rounds for random priorities.

    Args:
        count: number of points.
        pairs: (P, 2) int array of conflicting point indices.
        priority: (count,) distinct priorities.

    Returns:
        (count,) bool mask of kept points.
    """
    first_higher = priority[pairs[:, 0]] > priority[pairs[:, 1]]
    high = np.where(first_higher, pairs[:, 0], pairs[:, 1])
    low = np.where(first_higher, pairs[:, 1], pairs[:, 0])
    kept = np.zeros(count, dtype=bool)
    undecided = np.ones(count, dtype=bool)
    while undecided.any():
        live = undecided[high] & undecided[low]
        high, low = high[live], low[live]
        dominated = np.zeros(count, dtype=bool)
        dominated[low] = True
        new = undecided & ~dominated
        kept |= new
        undecided &= ~new
        undecided[low[new[high]]] = False
    return kept


def sample_surface_even(
    mesh: trimesh.Trimesh,
    spacing: float,
    seed: Seed,
    oversample: float = 6.0,
    radius_factor: float = 0.8,
) -> tuple[np.ndarray, np.ndarray]:
    """Evenly spaced (Poisson-disk like) points on the surface of `mesh`, with their normals.

    Dense uniform candidates (`oversample` per spacing**2 of area) are thinned greedily in random
    order so that no two kept points with similar normals lie closer than
    `radius_factor * spacing`. The density of kept points is uniform over area (about 0.8 per
    spacing**2 with the defaults), including on both sides of walls thinner than the radius.

    Args:
        mesh: triangle mesh, metres.
        spacing: target distance between neighbouring points, metres.
        seed: seed of the numpy generator (int or sequence of ints): same seed, same points.

    Returns:
        ((N, 3) float32 points, (N, 3) float32 unit normals of the faces they lie on).
    """
    if spacing <= 0.0:
        raise ValueError(f"spacing must be positive, got {spacing}")
    rng = np.random.default_rng(seed)
    candidates = max(64, int(np.ceil(oversample * mesh.area / spacing**2)))
    points, face = sample_surface_uniform(mesh, candidates, rng)
    normals = np.asarray(mesh.face_normals, dtype=np.float64)[face]
    pairs = cKDTree(points).query_pairs(radius_factor * spacing, output_type="ndarray")
    similar = np.einsum("ij,ij->i", normals[pairs[:, 0]], normals[pairs[:, 1]])
    pairs = pairs[similar > _CONFLICT_MIN_NORMAL_DOT]
    kept = greedy_independent_set(candidates, pairs, rng.permutation(candidates))
    return points[kept].astype(np.float32), normals[kept].astype(np.float32)
