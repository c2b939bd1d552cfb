"""Table-plane geometry: heights above a plane, the least-squares plane of points, its in-plane
axes, and whether points stand over a point set's footprint (``robot/segmentation.py``,
``robot/footprint.py``).

Frames and units: OpenCV camera frame, metres. A plane is ``(a, b, c, d)`` with
``a x + b y + c z + d = 0``, ``(a, b, c)`` a unit normal pointing towards the camera, so ``d > 0``
is the camera's distance from the plane and ``n . p + d`` a point's height above it.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, QhullError


def height_above(points: np.ndarray, plane: np.ndarray) -> np.ndarray:
    """(N,) signed heights in metres of (N, 3) camera-frame points above ``plane`` (4,)."""
    return points @ plane[:3] + plane[3]


def oriented_plane(normal: np.ndarray, d: float) -> np.ndarray:
    """(4,) plane with a unit normal pointing towards the camera (the origin on its positive
    side)."""
    n = np.asarray(normal, dtype=np.float64)
    scale = np.linalg.norm(n)
    plane = np.append(n, d) / scale
    return -plane if plane[3] < 0 else plane


def fit_plane(points: np.ndarray) -> np.ndarray:
    """(4,) least-squares plane (smallest principal axis through the centroid) of (N, 3) points,
    oriented towards the camera."""
    centroid = points.mean(axis=0)
    centred = points - centroid
    _, vectors = np.linalg.eigh(centred.T @ centred)  # eigenvalues ascending
    normal = vectors[:, 0]
    return oriented_plane(normal, -float(normal @ centroid))


def refine_plane(
    plane: np.ndarray, points: np.ndarray, threshold: float, rounds: int = 2
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares refit of ``plane`` (4,) to the (N, 3) points within ``threshold`` of it,
    ``rounds`` times. Returns the plane and the (N,) bool inliers of the last one."""
    inliers = np.abs(height_above(points, plane)) < threshold
    for _ in range(rounds):
        if inliers.sum() < 3:
            break
        plane = fit_plane(points[inliers])
        inliers = np.abs(height_above(points, plane)) < threshold
    return plane, inliers


def plane_basis(plane: np.ndarray) -> np.ndarray:
    """(3, 2) orthonormal in-plane axes of ``plane`` (4,)."""
    n = plane[:3]
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(n, helper)
    e1 /= np.linalg.norm(e1)
    return np.column_stack([e1, np.cross(n, e1)])


def inside_table(
    points: np.ndarray, table_points: np.ndarray, plane: np.ndarray, margin: float
) -> np.ndarray:
    """(N,) bool: (N, 3) points whose projection onto ``plane`` lies inside the convex hull of the
    projected (M, 3) ``table_points``, grown by ``margin`` metres."""
    basis = plane_basis(plane)
    table_2d = table_points @ basis
    try:
        hull = ConvexHull(table_2d)
    except QhullError:
        return np.zeros(len(points), dtype=bool)
    equations = hull.equations  # (F, 3): unit outward normal, offset; inside when <= 0
    distance = (points @ basis) @ equations[:, :2].T + equations[:, 2]
    return (distance <= margin).all(axis=1)
