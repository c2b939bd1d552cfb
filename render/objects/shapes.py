"""Mesh builders shared by the procedural classes (metres, z up, vertices about ``spacing`` apart).

- :func:`revolve`: a body of revolution from an (r, z) profile (can, cup, bowl, bottle, jar, tape,
  mug and pitcher bodies, handles as tori, the clamp's pivot), with ring sizes that follow the
  radius so that vertex density is uniform.
- :func:`extrude`: a prism from a shapely polygon with evenly triangulated caps (box, clamp).
- :func:`vessel_profiles`: the wall and cavity profiles of an open vessel from its outer profile.
- :func:`blob`: a star-shaped bumpy ellipsoid (fruit).
- :func:`union`, :func:`difference`: exact booleans (manifold3d through trimesh), so composite
  objects are single watertight solids.
"""

from __future__ import annotations

from itertools import pairwise
from typing import Any

import numpy as np
import shapely
import trimesh
from scipy.spatial import Delaunay
from shapely import affinity
from shapely.geometry import Polygon, box
from shapely.geometry.polygon import orient

Params = dict[str, Any]

_CORNER_DEGREES = 25.0  # profile vertices turning more than this are kept exactly when resampling
_AXIS_TOLERANCE = 1e-9  # profile points with r below this lie on the axis of revolution
_MIN_RING = 6  # fewest vertices on a ring of a body of revolution


def resample_polyline(points: np.ndarray, spacing: float, closed: bool = False) -> np.ndarray:
    """Resample a 2D polyline so that consecutive points are at most `spacing` apart.

    Vertices where the polyline turns by more than `_CORNER_DEGREES` (and the end points of an
    open polyline) are kept exactly; each smooth piece between them is resampled uniformly by
    arc length, so densely sampled curves come out `spacing` apart too.

    Args:
        points: (M, 2) vertices; for `closed`, the last one is not a repeat of the first.
        spacing: largest distance between consecutive output points (metres).
        closed: whether the polyline is a closed loop.

    Returns:
        (K, 2) float64 points (for `closed`, without repeating the first at the end).
    """
    pts = np.asarray(points, dtype=np.float64)
    keep = np.ones(len(pts), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-12
    pts = pts[keep]
    if closed and np.linalg.norm(pts[-1] - pts[0]) <= 1e-12:
        pts = pts[:-1]
    loop = np.vstack([pts, pts[:1]]) if closed else pts
    incoming = loop[1:-1] - loop[:-2]
    outgoing = loop[2:] - loop[1:-1]
    if closed:
        incoming = np.vstack([loop[-1] - loop[-2], incoming])
        outgoing = np.vstack([loop[1] - loop[0], outgoing])
    cos_turn = np.einsum("ij,ij->i", incoming, outgoing) / (
        np.linalg.norm(incoming, axis=1) * np.linalg.norm(outgoing, axis=1)
    )
    turn_corner = cos_turn < np.cos(np.radians(_CORNER_DEGREES))
    if closed:
        corners = np.flatnonzero(turn_corner)
        if len(corners) == 0:
            corners = np.array([0])
        loop = np.vstack([np.roll(pts, -corners[0], axis=0), pts[corners[0]]])
        corners = np.append(corners - corners[0], len(pts))
    else:
        corners = np.concatenate([[0], np.flatnonzero(turn_corner) + 1, [len(pts) - 1]])
    pieces = []
    for start, stop in pairwise(corners):
        piece = loop[start : stop + 1]
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(piece, axis=0), axis=1))])
        count = max(1, int(np.ceil(arc[-1] / spacing - 1e-9)))
        at = np.linspace(0.0, arc[-1], count + 1)[:-1]
        pieces.append(
            np.column_stack([np.interp(at, arc, piece[:, 0]), np.interp(at, arc, piece[:, 1])])
        )
    if not closed:
        pieces.append(pts[-1:])
    return np.vstack(pieces)


def _stitch_rings(
    a: np.ndarray, a_angles: np.ndarray, b: np.ndarray, b_angles: np.ndarray
) -> np.ndarray:
    """Triangles joining ring `a` to the next ring `b` of a body of revolution.

    Args:
        a, b: vertex indices of the rings (length 1 for a point on the axis).
        a_angles, b_angles: increasing angles of those vertices in [0, 2 pi).

    Returns:
        (len(a) + len(b), 3) faces (fewer for a point), wound outward for a profile traversed
        with the solid on its left (counter-clockwise in the (r, z) half plane).
    """
    if len(a) == 1:
        return np.column_stack([np.full(len(b), a[0]), np.roll(b, -1), b])
    if len(b) == 1:
        return np.column_stack([a, np.roll(a, -1), np.full(len(a), b[0])])
    two_pi = 2.0 * np.pi
    events = np.concatenate(
        [
            np.append(a_angles[1:], a_angles[0] + two_pi),
            np.append(b_angles[1:], b_angles[0] + two_pi),
        ]
    )
    is_a = np.concatenate([np.ones(len(a), dtype=bool), np.zeros(len(b), dtype=bool)])
    is_a = is_a[np.argsort(events, kind="stable")]
    i = np.cumsum(is_a) - is_a
    k = np.cumsum(~is_a) - ~is_a
    na, nb = len(a), len(b)
    advance_a = np.column_stack([a[i % na], a[(i + 1) % na], b[k % nb]])
    advance_b = np.column_stack([a[i % na], b[(k + 1) % nb], b[k % nb]])
    return np.where(is_a[:, None], advance_a, advance_b)


def revolve(profile: np.ndarray, spacing: float, closed: bool = False) -> trimesh.Trimesh:
    """A body of revolution about z from an (r, z) profile, with vertices about `spacing` apart.

    Args:
        profile: (M, 2) (r, z) points in metres traversed with the solid on the left (counter-
            clockwise). An open profile starts and ends on the axis (r = 0) and nowhere else
            touches it; a closed one (a loop, e.g. a torus section) stays off the axis.
        spacing: target vertex spacing, both along the profile and around each ring.
        closed: whether the profile is a closed loop (the solid then has genus 1).

    Returns:
        watertight mesh with outward winding.
    """
    prof = resample_polyline(profile, spacing, closed=closed)
    radius = prof[:, 0]
    if closed:
        if np.any(radius <= _AXIS_TOLERANCE):
            raise ValueError("a closed revolve profile must stay off the axis")
    else:
        if radius[0] > _AXIS_TOLERANCE or radius[-1] > _AXIS_TOLERANCE:
            raise ValueError("an open revolve profile must start and end on the axis")
        if np.any(radius[1:-1] <= _AXIS_TOLERANCE):
            raise ValueError("an open revolve profile may touch the axis only at its ends")
        radius = radius.copy()
        radius[[0, -1]] = 0.0
    counts = np.where(
        radius <= _AXIS_TOLERANCE,
        1,
        np.maximum(_MIN_RING, np.ceil(2.0 * np.pi * radius / spacing).astype(int)),
    )
    vertices, rings, angles = [], [], []
    start = 0
    for j, (r, z, n) in enumerate(zip(radius, prof[:, 1], counts, strict=True)):
        theta = 2.0 * np.pi * (np.arange(n) + 0.5 * (j % 2)) / n
        vertices.append(np.column_stack([r * np.cos(theta), r * np.sin(theta), np.full(n, z)]))
        rings.append(np.arange(start, start + n))
        angles.append(theta)
        start += n
    pairs = list(pairwise(range(len(rings))))
    if closed:
        pairs.append((len(rings) - 1, 0))
    faces = np.vstack([_stitch_rings(rings[p], angles[p], rings[q], angles[q]) for p, q in pairs])
    return trimesh.Trimesh(vertices=np.vstack(vertices), faces=faces, process=True)


def _lattice_in(polygon: Polygon, spacing: float, clearance: float) -> np.ndarray:
    """(K, 2) points of a triangular lattice of pitch `spacing` at least `clearance` inside."""
    x0, y0, x1, y1 = polygon.bounds
    row_height = spacing * np.sqrt(3.0) / 2.0
    ys = np.arange(y0, y1 + row_height, row_height)
    xs = np.arange(x0, x1 + spacing, spacing)
    grid_x = xs[None, :] + 0.5 * spacing * (np.arange(len(ys)) % 2)[:, None]
    grid = np.column_stack([grid_x.ravel(), np.repeat(ys, len(xs))])
    inner = polygon.buffer(-clearance)
    if inner.is_empty:
        return np.zeros((0, 2))
    return grid[shapely.contains_xy(inner, grid[:, 0], grid[:, 1])]


def _cap_triangulation(rings: list[np.ndarray], spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Counter-clockwise triangles covering the polygon bounded by `rings`, whose boundary edges
    are exactly the ring segments.

    Delaunay triangulation of the ring points and an interior lattice keeps vertex density
    uniform. Where Delaunay misses a boundary segment (acute notches), falls back to the exact
    polygon triangulation of the ring points alone (manifold3d), whose long edges the caller
    later bisects.

    Args:
        rings: resampled boundary rings, (Ki, 2) each: the exterior counter-clockwise first, then
            holes clockwise.
        spacing: lattice pitch in metres.

    Returns:
        ((P, 2) points: the ring points in order, then any lattice points; (F, 3) triangles).
    """
    polygon = Polygon(rings[0], rings[1:])
    boundary = np.vstack(rings)
    starts = np.cumsum([0] + [len(ring) for ring in rings])
    segments = np.vstack(
        [
            np.column_stack([np.arange(lo, hi), np.roll(np.arange(lo, hi), -1)])
            for lo, hi in pairwise(starts)
        ]
    )
    lattice = _lattice_in(polygon, spacing, clearance=0.6 * spacing)
    points = np.vstack([boundary, lattice])
    triangles = Delaunay(points).simplices
    centroids = points[triangles].mean(axis=1)
    triangles = triangles[shapely.contains_xy(polygon, centroids[:, 0], centroids[:, 1])]
    if not _covers_exactly(points, triangles, segments, polygon.area):
        vertices, triangles = trimesh.creation.triangulate_polygon(polygon, engine="manifold")
        lookup = {tuple(p): i for i, p in enumerate(np.round(boundary, 12))}
        mapping = np.array([lookup[tuple(p)] for p in np.round(vertices, 12)])
        points, triangles = boundary, mapping[triangles]
    a, b, c = (points[triangles[:, i]] for i in range(3))
    cross = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    triangles[cross < 0] = triangles[cross < 0][:, ::-1]
    return points, triangles


def _covers_exactly(
    points: np.ndarray, triangles: np.ndarray, segments: np.ndarray, area: float
) -> bool:
    """Whether `triangles` tile a region of `area` whose boundary edges are exactly `segments`."""
    if len(triangles) == 0:
        return False
    edges = np.sort(
        np.vstack([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1
    )
    unique, counts = np.unique(edges, axis=0, return_counts=True)
    border = {tuple(e) for e in unique[counts == 1]}
    if np.any(counts > 2) or border != {tuple(e) for e in np.sort(segments, axis=1)}:
        return False
    a, b, c = (points[triangles[:, i]] for i in range(3))
    tiled = 0.5 * np.abs(
        (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    )
    return bool(np.isclose(tiled.sum(), area, rtol=1e-6))


def extrude(polygon: Polygon, height: float, spacing: float) -> trimesh.Trimesh:
    """A prism from z = 0 to `height` over a shapely polygon, vertices about `spacing` apart.

    Args:
        polygon: cross-section in the xy plane (metres), holes allowed.
        height: prism height in metres.
        spacing: target vertex spacing on caps and walls.

    Returns:
        watertight mesh with outward winding.
    """
    polygon = orient(polygon, sign=1.0)
    rings = [resample_polyline(np.asarray(polygon.exterior.coords)[:-1], spacing, closed=True)]
    rings += [
        resample_polyline(np.asarray(r.coords)[:-1], spacing, closed=True)
        for r in polygon.interiors
    ]
    points, cap = _cap_triangulation(rings, spacing)
    n_points, n_boundary = len(points), sum(len(r) for r in rings)
    layers = max(1, int(np.ceil(height / spacing - 1e-9)))
    heights = np.linspace(0.0, height, layers + 1)
    vertices = [
        np.column_stack([points, np.zeros(n_points)]),
        np.column_stack([points, np.full(n_points, height)]),
    ]
    boundary = points[:n_boundary]
    for z in heights[1:-1]:
        vertices.append(np.column_stack([boundary, np.full(n_boundary, z)]))

    def index(layer: int, i: np.ndarray) -> np.ndarray:
        if layer == 0:
            return i
        if layer == layers:
            return n_points + i
        return 2 * n_points + (layer - 1) * n_boundary + i

    faces = [cap[:, ::-1], cap + n_points]
    start = 0
    for ring in rings:
        i = np.arange(start, start + len(ring))
        j = np.roll(i, -1)
        for layer in range(layers):
            lo_i, lo_j, hi_i, hi_j = (
                index(layer, i),
                index(layer, j),
                index(layer + 1, i),
                index(layer + 1, j),
            )
            faces += [np.column_stack([lo_i, lo_j, hi_j]), np.column_stack([lo_i, hi_j, hi_i])]
        start += len(ring)
    return trimesh.Trimesh(vertices=np.vstack(vertices), faces=np.vstack(faces), process=True)


def _profile_of(polygon: Polygon) -> np.ndarray:
    """The open (r, z) profile of a half-plane polygon that touches the axis r = 0 along one
    segment: counter-clockwise from its lowest axis point to its highest, the axis segment left
    out. Input for `revolve`."""
    ring = np.asarray(orient(polygon, sign=1.0).exterior.coords)[:-1]
    on_axis = np.abs(ring[:, 0]) <= 1e-9
    if on_axis.sum() < 2:
        raise ValueError("the polygon does not touch the axis along a segment")
    axis_index = np.flatnonzero(on_axis)
    bottom = axis_index[np.argmin(ring[axis_index, 1])]
    top = axis_index[np.argmax(ring[axis_index, 1])]
    rolled = np.roll(ring, -bottom, axis=0)
    profile = rolled[: (top - bottom) % len(ring) + 1].copy()
    profile[[0, -1], 0] = 0.0
    return profile


def vessel_profiles(outer: np.ndarray, wall: float, bottom: float) -> tuple[np.ndarray, np.ndarray]:
    """Wall and cavity profiles of an open vessel (cup, bowl, mug, pitcher) with a flat rim.

    Args:
        outer: (M, 2) outer (r, z) profile from the axis at the bottom (r = 0) to the rim; the
            rim is its last point (highest z).
        wall: wall thickness in metres (inward offset of the outer surface).
        bottom: bottom thickness in metres above the lowest axis point (at least `wall`).

    Returns:
        (wall profile: the solid vessel, open, for `revolve`;
         cavity profile: the inside, continued above the rim, for subtracting from composites).
    """
    outer = np.asarray(outer, dtype=np.float64)
    rim_r, rim_z = outer[-1]
    above = rim_z + 0.05 + 0.5 * (rim_z - outer[:, 1].min())
    extended = Polygon(np.vstack([outer, [(rim_r, above), (0.0, above)]]))
    silhouette = shapely.union(extended, affinity.scale(extended, -1.0, 1.0, origin=(0.0, 0.0)))
    floor = outer[0, 1] + max(bottom, wall)
    half_plane = box(0.0, floor, 2.0 * rim_r + 1.0, above)
    cavity = silhouette.buffer(-wall, quad_segs=8).intersection(half_plane)
    solid = Polygon(np.vstack([outer, [(0.0, rim_z)]]))
    return _profile_of(solid.difference(cavity)), _profile_of(cavity)


def torus_handle(
    center_x: float,
    center_z: float,
    major_radius: float,
    half_thickness: float,
    half_width: float,
    spacing: float,
) -> trimesh.Trimesh:
    """A ring in the xz plane around (center_x, 0, center_z): elliptic cross-section with
    `half_thickness` in the ring's plane and `half_width` along y. Built by `revolve`."""
    t = np.linspace(0.0, 2.0 * np.pi, 64, endpoint=False)
    section = np.column_stack([major_radius + half_thickness * np.cos(t), half_width * np.sin(t)])
    ring = revolve(section, spacing, closed=True)
    ring.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2.0, [1.0, 0.0, 0.0]))
    ring.apply_translation([center_x, 0.0, center_z])
    return ring


def cylinder(radius: float, z0: float, z1: float, spacing: float) -> trimesh.Trimesh:
    """A closed cylinder about z from `z0` to `z1`, by `revolve`."""
    return revolve(np.array([(0.0, z0), (radius, z0), (radius, z1), (0.0, z1)]), spacing)


def hull(points: np.ndarray, spacing: float) -> trimesh.Trimesh:
    """Convex hull of `points` with edges bisected down to `spacing`."""
    hull = trimesh.convex.convex_hull(np.asarray(points, dtype=np.float64))
    vertices, faces = trimesh.remesh.subdivide_to_size(
        hull.vertices, hull.faces, max_edge=spacing, max_iter=16
    )
    return trimesh.Trimesh(vertices=vertices, faces=faces, process=True)


def union(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    return trimesh.boolean.union(meshes, engine="manifold")


def difference(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    return trimesh.boolean.difference(meshes, engine="manifold")


def _fibonacci_directions(count: int) -> np.ndarray:
    """(count, 3) unit vectors spread evenly over the sphere (Fibonacci lattice)."""
    i = np.arange(count) + 0.5
    z = 1.0 - 2.0 * i / count
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    rho = np.sqrt(1.0 - z**2)
    return np.column_stack([rho * np.cos(phi), rho * np.sin(phi), z])


def _blob_radius(directions: np.ndarray, params: Params) -> np.ndarray:
    """Radius of the fruit surface along unit `directions`: ellipsoid times smooth bumps times
    the pole factor 1 + taper P3(z) + pointedness P4(z) (z: the direction's up component; the
    Legendre polynomials of degree 3 and 4, since degrees 1 and 2 are to first order a shift
    and a stretch, which the canonical frame and per-axis scaling undo)."""
    a, b, c = params["semi_axes"]
    ellipsoid = 1.0 / np.sqrt(
        (directions[:, 0] / a) ** 2 + (directions[:, 1] / b) ** 2 + (directions[:, 2] / c) ** 2
    )
    bumps = np.zeros(len(directions))
    for amplitude, frequency, phase, axis in zip(
        params["bump_amplitudes"],
        params["bump_frequencies"],
        params["bump_phases"],
        params["bump_axes"],
        strict=True,
    ):
        bumps += amplitude * np.cos(frequency * directions @ np.asarray(axis) + phase)
    up = directions[:, 2]
    legendre_3 = 0.5 * (5.0 * up**3 - 3.0 * up)
    legendre_4 = 0.125 * (35.0 * up**4 - 30.0 * up**2 + 3.0)
    poles = 1.0 + params["taper"] * legendre_3 + params["pointedness"] * legendre_4
    return ellipsoid * (1.0 + bumps) * poles


def blob(params: Params, spacing: float) -> trimesh.Trimesh:
    """A star-shaped closed surface r(direction) (see `_blob_radius`), vertices about `spacing`
    apart: a Fibonacci sphere triangulated by its convex hull, then mapped radially."""
    area_per_vertex = 0.5 * np.sqrt(3.0) * spacing**2  # equilateral triangles of side spacing

    def with_vertices(count: int) -> trimesh.Trimesh:
        sphere = trimesh.convex.convex_hull(_fibonacci_directions(max(count, 32)))
        directions = sphere.vertices / np.linalg.norm(sphere.vertices, axis=1, keepdims=True)
        radius = _blob_radius(directions, params)
        return trimesh.Trimesh(directions * radius[:, None], sphere.faces, process=True)

    a, b, c = params["semi_axes"]
    first = with_vertices(int(4.0 * np.pi * (a * b * c) ** (2.0 / 3.0) / area_per_vertex))
    return with_vertices(int(first.area / area_per_vertex))  # corrected for the true area
