"""Point-to-point ICP and radius-limited nearest neighbours over one k-d tree of a view's points.

Every transfer of a query aligns its experience onto the same input points (three ICPs and a
surface agreement each, :mod:`dgcmjax.experience.transfer`), so :class:`PointTree` builds the
tree of them once (median splits on the axis of widest spread, leaves of ``LEAF_SIZE`` points)
and every search reuses it. A search returns the exact nearest point (a k-d tree's answer, up to
which of two equidistant points it names).

:meth:`PointTree.icp` is Open3D's ``registration_icp`` with
``TransformationEstimationPointToPoint()`` and ``ICPConvergenceCriteria(max_iteration=30)``, step
for step: match each moved source point to its nearest target strictly within the distance; fit
the update by Umeyama's method without scale on the matches (Eigen's, with its Jacobi SVD, whose
choice settles the rotation when the matches lie on a line; identity when there are none); apply
it to the transform and to the moved points; stop after ``max_iteration`` updates or once fitness
and inlier RMSE both changed by less than 1e-6. An iteration's search starts from the point each
source point matched before (a bound, not an answer: any nearer point still wins).
tests/test_transfer.py compares it with Open3D's own ICP. Compiled code is cached next to this
file on first use (numba, as ``render.kernels``).
"""

from __future__ import annotations

import numba
import numpy as np

RELATIVE_FITNESS = 1e-6  # Open3D ICPConvergenceCriteria's defaults
RELATIVE_RMSE = 1e-6
MAX_ITERATION = 30
LEAF_SIZE = 8  # points a leaf holds at most
_STACK = 128  # deeper than any tree of 2^63 points with median splits

_kernel = numba.njit(cache=True, nogil=True)


@_kernel
def _build(points: np.ndarray, leaf_size: int):
    """The tree of (M, 3) points: (perm (M,), then per node start, end, dim (-1: leaf), split,
    left, right, box (nodes, 6): its points' min and max). Node 0 is the root; a node's points
    are ``points[perm[start:end]]``."""
    m = points.shape[0]
    perm = np.arange(m)
    cap = 2 * m + 1
    start = np.zeros(cap, np.int64)
    end = np.zeros(cap, np.int64)
    dim = np.full(cap, -1, np.int64)
    split = np.zeros(cap)
    left = np.zeros(cap, np.int64)
    right = np.zeros(cap, np.int64)
    box = np.zeros((cap, 6))
    end[0] = m
    nodes = 1
    todo = np.zeros(cap, np.int64)
    top = 1
    while top > 0:
        top -= 1
        node = todo[top]
        lo, hi = start[node], end[node]
        if hi == lo:  # the root of no points
            continue
        idx = perm[lo:hi].copy()
        widest, axis = -1.0, 0
        for a in range(3):
            c = points[idx, a]
            box[node, a], box[node, 3 + a] = c.min(), c.max()
            if c.max() - c.min() > widest:
                widest, axis = c.max() - c.min(), a
        if hi - lo <= leaf_size:
            continue
        idx = idx[np.argsort(points[idx, axis], kind="mergesort")]
        perm[lo:hi] = idx
        mid = (lo + hi) // 2
        dim[node], split[node] = axis, points[perm[mid], axis]
        left[node], right[node] = nodes, nodes + 1
        start[nodes], end[nodes] = lo, mid
        start[nodes + 1], end[nodes + 1] = mid, hi
        todo[top], todo[top + 1] = nodes, nodes + 1
        top += 2
        nodes += 2
    return (
        perm,
        start[:nodes],
        end[:nodes],
        dim[:nodes],
        split[:nodes],
        left[:nodes],
        right[:nodes],
        box[:nodes].copy(),
    )


@_kernel
def _box_sq(q: np.ndarray, box: np.ndarray, node: int) -> float:
    """Squared distance from the point ``q`` to a node's bounding box (0 inside)."""
    d = 0.0
    for a in range(3):
        gap = max(box[node, a] - q[a], q[a] - box[node, 3 + a], 0.0)
        d += gap * gap
    return d


@_kernel
def _nearest_one(q, points, start, end, dim, split, left, right, box, best, best_j, stack):
    """(index, squared distance) of the nearest of the tree's ``points`` (in tree order) to
    ``q`` strictly nearer than ``best`` (squared), or the given ``(best_j, best)``; ``stack`` is
    (_STACK,) scratch. A node whose box lies no nearer than the best so far is skipped."""
    stack[0] = 0
    top = 1
    while top > 0:
        top -= 1
        node = stack[top]
        if _box_sq(q, box, node) >= best:
            continue
        while dim[node] >= 0:
            diff = q[dim[node]] - split[node]
            near, far = (left[node], right[node]) if diff < 0 else (right[node], left[node])
            if diff * diff < best:
                stack[top] = far
                top += 1
            node = near
        for j in range(start[node], end[node]):
            d0, d1, d2 = q[0] - points[j, 0], q[1] - points[j, 1], q[2] - points[j, 2]
            d = d0 * d0 + d1 * d1 + d2 * d2
            if d < best:
                best, best_j = d, j
    return best_j, best


@_kernel
def _match(moved, points, start, end, dim, split, left, right, box, r2, index, sq, warm) -> int:
    """Nearest tree point strictly within sqrt(``r2``) of each (N, 3) ``moved`` point into
    ``index`` (-1: none) and ``sq`` (its squared distance, 0 for none); with ``warm`` the search
    is bounded by the distance to the point ``index`` already names. Returns the match count."""
    count = 0
    stack = np.empty(_STACK, np.int64)
    for i in range(moved.shape[0]):
        q = moved[i]
        best, best_j = r2, -1
        j = index[i]
        if warm and j >= 0:
            d0, d1, d2 = q[0] - points[j, 0], q[1] - points[j, 1], q[2] - points[j, 2]
            d = d0 * d0 + d1 * d1 + d2 * d2
            if d < r2:
                best, best_j = d, j
        best_j, best = _nearest_one(
            q, points, start, end, dim, split, left, right, box, best, best_j, stack
        )
        index[i] = best_j
        sq[i] = best if best_j >= 0 else 0.0
        count += best_j >= 0
    return count


@_kernel
def _rotate(M: np.ndarray, p: int, q: int, c: float, s: float, rows: bool) -> None:
    """Eigen's ``apply_rotation_in_the_plane`` on rows (or columns) p and q of a 3 x 3 ``M``:
    x <- c x + s y, y <- -s x + c y."""
    if c == 1.0 and s == 0.0:
        return
    for i in range(3):
        x, y = (M[p, i], M[q, i]) if rows else (M[i, p], M[i, q])
        if rows:
            M[p, i], M[q, i] = c * x + s * y, -s * x + c * y
        else:
            M[i, p], M[i, q] = c * x + s * y, -s * x + c * y


@_kernel
def _jacobi_svd(A: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(U, singular values, V) of a 3 x 3 ``A = U diag(s) V^T`` by Eigen's two-sided Jacobi SVD
    (``Eigen::JacobiSVD``, which Open3D's Umeyama step calls), step for step: where the
    cross-covariance is rank-deficient (matches on a line) LAPACK picks other, equally
    least-squares, singular vectors, and so another rotation than Open3D's."""
    tiny = 2.2250738585072014e-308  # numeric_limits<double>::min()
    precision = 2.0 * 2.220446049250313e-16
    scale = np.abs(A).max()
    if scale == 0.0:
        scale = 1.0
    W = A / scale
    U, V = np.eye(3), np.eye(3)
    max_diag = max(abs(W[0, 0]), abs(W[1, 1]), abs(W[2, 2]))
    finished = False
    while not finished:
        finished = True
        for p in range(1, 3):
            for q in range(p):
                threshold = max(tiny, precision * max_diag)
                if abs(W[p, q]) > threshold or abs(W[q, p]) > threshold:
                    finished = False
                    m00, m01, m10, m11 = W[p, p], W[p, q], W[q, p], W[q, q]
                    t, d = m00 + m11, m10 - m01
                    if abs(d) < tiny:
                        c1, s1 = 1.0, 0.0
                    else:
                        u = t / d
                        tmp = np.sqrt(1.0 + u * u)
                        c1, s1 = u / tmp, 1.0 / tmp
                    n00, n01 = c1 * m00 + s1 * m10, c1 * m01 + s1 * m11
                    n11 = -s1 * m01 + c1 * m11
                    if 2.0 * abs(n01) < tiny:
                        cr, sr = 1.0, 0.0
                    else:
                        tau = (n00 - n11) / (2.0 * abs(n01))
                        w = np.sqrt(tau * tau + 1.0)
                        tt = 1.0 / (tau + w) if tau > 0 else 1.0 / (tau - w)
                        sign_t = 1.0 if tt > 0 else -1.0
                        nn = 1.0 / np.sqrt(tt * tt + 1.0)
                        cr, sr = nn, -sign_t * (n01 / abs(n01)) * abs(tt) * nn
                    cl, sl = c1 * cr + s1 * sr, s1 * cr - c1 * sr  # rot1 * j_right^T
                    _rotate(W, p, q, cl, sl, True)
                    _rotate(U, p, q, cl, sl, False)
                    _rotate(W, p, q, cr, -sr, False)
                    _rotate(V, p, q, cr, -sr, False)
                    max_diag = max(max_diag, abs(W[p, p]), abs(W[q, q]))
    sv = np.empty(3)
    for i in range(3):
        sv[i] = abs(W[i, i])
        if W[i, i] < 0:
            U[:, i] = -U[:, i]
    sv *= scale
    for i in range(3):  # descending, by Eigen's swaps
        pos = i
        for j in range(i + 1, 3):
            if sv[j] > sv[pos]:
                pos = j
        if sv[pos] == 0.0:
            break
        if pos != i:
            sv[i], sv[pos] = sv[pos], sv[i]
            for r in range(3):
                U[r, i], U[r, pos] = U[r, pos], U[r, i]
                V[r, i], V[r, pos] = V[r, pos], V[r, i]
    return U, sv, V


@_kernel
def _umeyama(moved: np.ndarray, points: np.ndarray, index: np.ndarray) -> np.ndarray:
    """(4, 4) rigid transform best taking the matched ``moved`` points onto their ``points``
    (Eigen's ``umeyama`` without scale, as Open3D's point-to-point step: means as sums times
    1 / n, the cross-covariance's SVD by :func:`_jacobi_svd`); identity when nothing matched."""
    T = np.eye(4)
    n = 0
    ms, mt = np.zeros(3), np.zeros(3)
    for i in range(moved.shape[0]):
        j = index[i]
        if j >= 0:
            n += 1
            for a in range(3):
                ms[a] += moved[i, a]
                mt[a] += points[j, a]
    if n == 0:
        return T
    one_over_n = 1.0 / n
    ms *= one_over_n
    mt *= one_over_n
    sigma = np.zeros((3, 3))
    for i in range(moved.shape[0]):
        j = index[i]
        if j >= 0:
            for a in range(3):
                t = points[j, a] - mt[a]
                for b in range(3):
                    sigma[a, b] += t * (moved[i, b] - ms[b])
    u, _, v = _jacobi_svd(sigma * one_over_n)
    s = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(v) < 0:
        s[2, 2] = -1.0
    R = u @ s @ v.T
    T[:3, :3] = R
    T[:3, 3] = mt - R @ ms
    return T


@_kernel
def _transform(points: np.ndarray, T: np.ndarray, out: np.ndarray) -> None:
    """(N, 3) ``points`` moved by the (4, 4) ``T`` into ``out`` (which may be ``points``)."""
    for i in range(points.shape[0]):
        x, y, z = points[i, 0], points[i, 1], points[i, 2]
        for a in range(3):
            out[i, a] = T[a, 0] * x + T[a, 1] * y + T[a, 2] * z + T[a, 3]


@_kernel
def _icp(source, points, start, end, dim, split, left, right, box, init, max_distance, iterations):
    """Open3D's point-to-point ``RegistrationICP`` loop (module docstring): (T, fitness)."""
    n = source.shape[0]
    index = np.full(n, -1, np.int64)
    sq = np.zeros(n)
    r2 = max_distance * max_distance
    T = init.copy()
    moved = np.empty_like(source)
    _transform(source, T, moved)
    count = _match(moved, points, start, end, dim, split, left, right, box, r2, index, sq, False)
    fitness = count / n
    rmse = np.sqrt(np.sum(sq) / count) if count else 0.0
    for _ in range(iterations):
        update = _umeyama(moved, points, index)
        T = update @ T
        _transform(moved, update, moved)
        last_fitness, last_rmse = fitness, rmse
        count = _match(moved, points, start, end, dim, split, left, right, box, r2, index, sq, True)
        fitness = count / n
        rmse = np.sqrt(np.sum(sq) / count) if count else 0.0
        if abs(last_fitness - fitness) < RELATIVE_FITNESS and abs(last_rmse - rmse) < RELATIVE_RMSE:
            break
    return T, fitness


class PointTree:
    """A k-d tree of (M, 3) finite points (metres) for nearest-neighbour searches and ICP."""

    def __init__(self, points: np.ndarray) -> None:
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if not np.isfinite(p).all():
            raise ValueError("points must be finite: drop the pixels without depth first")
        perm, *self._nodes = _build(p, LEAF_SIZE)
        self.points = np.ascontiguousarray(p[perm])  # (M, 3), the tree's order

    def __len__(self) -> int:
        return self.points.shape[0]

    def nearest(self, queries: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """For (N, 3) ``queries``: (N,) index into :attr:`points` of the nearest point strictly
        within ``radius`` (metres) or -1, and (N,) its distance (inf where none)."""
        q = np.ascontiguousarray(queries, dtype=np.float64).reshape(-1, 3)
        index = np.full(q.shape[0], -1, np.int64)
        sq = np.zeros(q.shape[0])
        if len(self):
            _match(q, self.points, *self._nodes, float(radius) ** 2, index, sq, False)
        return index, np.where(index >= 0, np.sqrt(sq), np.inf)

    def icp(
        self,
        source: np.ndarray,
        init: np.ndarray,
        max_distance: float,
        max_iteration: int = MAX_ITERATION,
    ) -> tuple[np.ndarray, float]:
        """Point-to-point ICP of (N, 3) ``source`` onto these points from the (4, 4) ``init``
        (module docstring). Returns the (4, 4) refined transform and its fitness (the fraction
        of source points matched within ``max_distance`` metres at it).

        Raises:
            ValueError: ``max_distance`` is not positive (Open3D refuses it too).
        """
        if not max_distance > 0:
            raise ValueError(f"max_distance must be positive (metres), got {max_distance}")
        s = np.ascontiguousarray(source, dtype=np.float64).reshape(-1, 3)
        T0 = np.ascontiguousarray(init, dtype=np.float64)
        if s.shape[0] == 0 or len(self) == 0:
            return T0.copy(), 0.0
        T, fitness = _icp(s, self.points, *self._nodes, T0, float(max_distance), int(max_iteration))
        return T, float(fitness)
