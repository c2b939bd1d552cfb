"""Exact k-nearest-neighbour retrieval of descriptors by Euclidean distance.

:class:`DescriptorIndex` holds an (N, D) float32 matrix of descriptors and their int64 ids and
answers "which k stored descriptors are nearest to this query?" exactly: the answer is the brute
force one (``np.linalg.norm`` + ``argsort``) up to ties within float32 rounding.

How it is faster than brute force and still exact (for N >= ``quantise_min_rows``):

1. Every row x is also kept as 8-bit codes c on a grid ``x~ = lo + step * c`` (``lo`` per
   dimension, one ``step``), together with its exact quantisation error ``e_x = ||x - x~||``.
2. The query q is put on the same grid (q~, error ``e_q``). Then ``||x~ - q~|| = step * ||c - c_q||``
   is an *integer* computation, and by the triangle inequality the true distance lies within
   ``||x~ - q~|| +- (e_x + e_q)``. One compiled pass over the codes (a quarter of the float data's
   bytes) gives every row's bounds and the k-th smallest upper bound ``tau``.
3. Only rows whose lower bound is at most ``tau`` can be among the k nearest; those few candidates
   are re-ranked with exact float32 distances.

The bounds hold for any data (a row that fell outside the grid just has a large ``e_x`` and is
always re-ranked), so the result never depends on how well the grid fits; only the speed does.
Below ``quantise_min_rows`` rows, and when k is a large fraction of N, every row is compared
exactly. Compiled code is cached next to this file on first use (numba, as ``render.kernels``).

``python -m dgcmjax.commands.bench_knn`` benchmarks it against a plain numpy search.
"""

from __future__ import annotations

import math
import threading

import numba
import numpy as np

# OpenMP before TBB: this machine's TBB is too old for numba and only warns on every import.
numba.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]

QUANTISE_MIN_ROWS = 16_384  # below this an exact pass over all rows is as fast (about 2 ms)
_LEVELS = 255  # codes 0..255 (uint8)
_QUERY_CODE_RANGE = (-256, 511)  # query codes may leave the grid (smaller e_q); int32-safe sums
_WIDE, _NARROW = 256, 64  # the coarse dot's unrolled widths; code rows are padded to 64 bytes
_GRID_MARGIN = 1 / 64  # the grid spans the data's range widened by this fraction at each end
_SLACK = 1e-4  # relative widening of the candidate threshold, covering float rounding
_GROWTH = 1.5  # capacity growth factor of appends
_MAX_QUANTISED_DIM = 4096  # int32 dot products cannot overflow up to this dimension
_PARALLEL_MIN_ELEMENTS = 1 << 22  # smaller exact passes run on one thread (a launch costs ~0.1 ms)

_FAST = {"reassoc", "contract", "nsz", "arcp"}  # vectorised float sums; no finite-math assumption
_kernel = numba.njit(cache=True, nogil=True)
_fast_kernel = numba.njit(cache=True, nogil=True, fastmath=_FAST)
_parallel = numba.njit(cache=True, nogil=True, parallel=True)
_fast_parallel = numba.njit(cache=True, nogil=True, parallel=True, fastmath=_FAST)


# --------------------------------------------------------------------------- compiled kernels


@_fast_kernel
def _row_sqdist(x: np.ndarray, r: int, q: np.ndarray) -> float:
    """Squared distance between row ``r`` of ``x`` (float32) and ``q`` (float32), float32."""
    s = np.float32(0.0)
    for j in range(q.shape[0]):
        v = x[r, j] - q[j]
        s += v * v
    return s


@_fast_kernel
def _sqdist_range(x: np.ndarray, start: int, stop: int, q: np.ndarray, out: np.ndarray) -> None:
    """``out[r] = ||x[r] - q||^2`` for rows start..stop-1."""
    for r in range(start, stop):
        out[r] = _row_sqdist(x, r, q)


@_fast_parallel
def _sqdist_chunks(x: np.ndarray, n: int, q: np.ndarray, out: np.ndarray, chunks: int) -> None:
    """``out[r] = ||x[r] - q||^2`` for rows 0..n-1, ``chunks`` ranges in parallel."""
    size = (n + chunks - 1) // chunks
    for c in numba.prange(chunks):
        _sqdist_range(x, c * size, min(n, (c + 1) * size), q, out)


@_fast_kernel
def _sqdist_rows(x: np.ndarray, rows: np.ndarray, q: np.ndarray, out: np.ndarray) -> None:
    """``out[i] = ||x[rows[i]] - q||^2`` (one thread: candidates are few, a launch costs more)."""
    for i in range(rows.shape[0]):
        out[i] = _row_sqdist(x, rows[i], q)


@_parallel
def _quantise(
    x: np.ndarray,
    lo: np.ndarray,
    step: float,
    start: int,
    stop: int,
    codes: np.ndarray,
    norms: np.ndarray,
    err: np.ndarray,
) -> int:
    """Codes of rows start..stop-1 on the grid ``lo + step * c``; returns how many were clipped.

    Writes ``codes[r, :D]`` (uint8, the padding stays 0), ``norms[r] = sum c^2`` (int32) and
    ``err[r] = ||x[r] - (lo + step * c)||`` (float32, computed in float64).
    """
    d = x.shape[1]
    clipped = 0
    for r in numba.prange(start, stop):
        sq_norm = 0
        sq_err = 0.0
        outside = 0
        for j in range(d):
            t = np.rint((np.float64(x[r, j]) - lo[j]) / step)
            if t < 0.0 or t > _LEVELS:
                outside = 1
                t = min(max(t, 0.0), float(_LEVELS))
            c = int(t)
            codes[r, j] = c
            sq_norm += c * c
            e = np.float64(x[r, j]) - (lo[j] + step * c)
            sq_err += e * e
        norms[r] = sq_norm
        err[r] = math.sqrt(sq_err)
        clipped += outside
    return clipped


@_kernel
def _code_dot(row: np.ndarray, cq: np.ndarray) -> int:
    """Integer dot product of a uint8 code row and int16 query codes (both padded to 64)."""
    s = np.int32(0)
    j = 0
    while j + _WIDE <= row.shape[0]:
        a = row[j : j + _WIDE]
        b = cq[j : j + _WIDE]
        for t in range(_WIDE):  # a fixed trip count: vectorised as 16-bit multiply-adds
            s += np.int32(a[t]) * np.int32(b[t])
        j += _WIDE
    while j < row.shape[0]:
        a = row[j : j + _NARROW]
        b = cq[j : j + _NARROW]
        for t in range(_NARROW):
            s += np.int32(a[t]) * np.int32(b[t])
        j += _NARROW
    return np.int32(s)  # the truncation lets LLVM keep the whole sum in 32-bit lanes


@_kernel
def _insert_sorted(best: np.ndarray, value: float) -> None:
    """Insert ``value`` into the ascending array ``best``, dropping its largest entry."""
    p = best.shape[0] - 1
    while p > 0 and best[p - 1] > value:
        best[p] = best[p - 1]
        p -= 1
    best[p] = value


@_parallel
def _coarse_pass(
    codes: np.ndarray,
    norms: np.ndarray,
    err: np.ndarray,
    err_min: float,
    n: int,
    cq: np.ndarray,
    q_norm: int,
    step: float,
    k: int,
    chunks: int,
    sq_out: np.ndarray,
) -> np.ndarray:
    """Grid distances of rows 0..n-1 to the query and each chunk's k smallest upper bounds.

    Writes ``sq_out[r] = ||c_r - c_q||^2`` (int32); returns (chunks, k) float64, ascending per
    chunk, of the upper bounds ``step * sqrt(sq_out[r]) + err[r]`` (inf where a chunk has fewer
    than k rows). The hot loop is integer only: a bound is evaluated only for rows whose
    ``sq`` could beat the chunk's k-th (given ``err[r] >= err_min``).
    """
    best = np.full((chunks, k), np.inf)
    size = (n + chunks - 1) // chunks
    for c in numba.prange(chunks):
        mine = best[c]
        gate = np.inf  # rows with sq >= gate cannot enter ``mine``
        for r in range(c * size, min(n, (c + 1) * size)):
            sq = norms[r] + q_norm - 2 * _code_dot(codes[r], cq)
            sq_out[r] = sq
            if sq < gate:
                upper = step * math.sqrt(np.float64(sq)) + err[r]
                if upper < mine[k - 1]:
                    _insert_sorted(mine, upper)
                    reach = max(mine[k - 1] - err_min, 0.0) / step
                    gate = reach * reach
    return best


@_kernel
def _lower_bound_below(
    sq: np.ndarray,
    err: np.ndarray,
    err_max: float,
    n: int,
    step: float,
    threshold: float,
    out: np.ndarray,
) -> int:
    """Rows r < n with ``step * sqrt(sq[r]) - err[r] <= threshold`` into ``out``; their count."""
    reach = (threshold + err_max) / step
    gate = reach * reach  # rows above cannot qualify whatever their err
    m = 0
    for r in range(n):
        if sq[r] <= gate and step * math.sqrt(np.float64(sq[r])) - err[r] <= threshold:
            out[m] = r
            m += 1
    return m


# --------------------------------------------------------------------------- the index


def _as_matrix(descriptors: np.ndarray, dim: int | None) -> np.ndarray:
    """``descriptors`` as an (M, D) float32 matrix (a (D,) vector is one row), checked finite."""
    x = np.asarray(descriptors, dtype=np.float32)
    if x.ndim == 1:
        x = x[None]
    if x.ndim != 2 or (dim is not None and x.shape[1] != dim):
        want = f"(M, {dim})" if dim is not None else "(M, D)"
        raise ValueError(f"descriptors must have shape {want}, got {np.shape(descriptors)}")
    if not np.isfinite(x).all():
        raise ValueError("descriptors must be finite (found NaN or inf)")
    return x


def _as_ids(ids: np.ndarray, m: int) -> np.ndarray:
    """``ids`` as an (m,) int64 array (ValueError unless m integers)."""
    out = np.asarray(ids)
    if out.shape != (m,) or not (out.dtype.kind in "iu" or out.size == 0):
        raise ValueError(f"ids must be an ({m},) integer array, got {out.dtype} {out.shape}")
    return out.astype(np.int64)


def _grow(buffer: np.ndarray, used: int, capacity: int) -> np.ndarray:
    """A zeroed buffer of ``capacity`` rows holding the first ``used`` rows of ``buffer``."""
    out = np.zeros((capacity, *buffer.shape[1:]), dtype=buffer.dtype)
    out[:used] = buffer[:used]
    return out


class _Grid:
    """The 8-bit codes of an index's rows: grid, codes, code norms, errors (see module doc)."""

    def __init__(self, x: np.ndarray, capacity: int) -> None:
        """Choose the grid from the rows ``x`` (M, D) float32 and code them."""
        n, d = x.shape
        lo, hi = x.min(axis=0).astype(np.float64), x.max(axis=0).astype(np.float64)
        margin = (hi - lo) * _GRID_MARGIN
        self.lo = lo - margin
        span = float((hi + margin - self.lo).max())
        self.step = span / _LEVELS if span > 0.0 else 1.0
        padded = -(-d // _NARROW) * _NARROW
        self.codes = np.zeros((capacity, padded), dtype=np.uint8)
        self.norms = np.zeros(capacity, dtype=np.int32)
        self.err = np.zeros(capacity, dtype=np.float32)
        self.rows_at_build = n
        self.rows = 0
        self.clipped = 0
        self.err_min, self.err_max = np.inf, 0.0  # over the coded rows
        self.extend(x, n)

    def extend(self, x: np.ndarray, n: int) -> None:
        """Code rows ``self.rows``..n-1 of the index matrix ``x`` (growing with it)."""
        if self.codes.shape[0] < x.shape[0]:
            self.codes = _grow(self.codes, self.rows, x.shape[0])
            self.norms = _grow(self.norms, self.rows, x.shape[0])
            self.err = _grow(self.err, self.rows, x.shape[0])
        if n > self.rows:
            self.clipped += _quantise(
                x, self.lo, self.step, self.rows, n, self.codes, self.norms, self.err
            )
            new = self.err[self.rows : n]
            self.err_min = min(self.err_min, float(new.min()))
            self.err_max = max(self.err_max, float(new.max()))
            self.rows = n

    def stale(self, n: int) -> bool:
        """Whether a grid chosen afresh would fit n rows markedly better (then rebuild)."""
        return n >= 2 * self.rows_at_build or self.clipped > self.rows_at_build // 64

    def query_codes(self, q: np.ndarray) -> tuple[np.ndarray, int, float]:
        """(padded int16 codes, sum of their squares, ||q - q~||) of a (D,) query."""
        t = np.clip(np.rint((q.astype(np.float64) - self.lo) / self.step), *_QUERY_CODE_RANGE)
        cq = np.zeros(self.codes.shape[1], dtype=np.int16)
        cq[: q.shape[0]] = t
        err = float(np.linalg.norm(q - (self.lo + self.step * t)))
        return cq, int(np.sum(t.astype(np.int64) ** 2)), err


class DescriptorIndex:
    """Exact k-nearest-neighbour search over (N, D) float32 descriptors with int64 ids.

    Args:
        descriptors: (N, D) float32 (converted if another float type); may be (0, D).
        ids: (N,) integer ids returned by :meth:`search` (any values, typically database ids).
        copy: False adopts a C-contiguous float32 ``descriptors`` without copying (the caller must
            not modify it afterwards).
        quantise_min_rows: from this many rows on, searches prune with 8-bit codes first.

    Thread-safe: appends and searches are serialised by a lock.
    """

    def __init__(
        self,
        descriptors: np.ndarray,
        ids: np.ndarray,
        *,
        copy: bool = True,
        quantise_min_rows: int = QUANTISE_MIN_ROWS,
    ) -> None:
        x = _as_matrix(descriptors, None)
        self._x = np.array(x, copy=True) if copy else np.ascontiguousarray(x)
        self._ids = _as_ids(ids, x.shape[0])
        self._n = x.shape[0]
        self._grid: _Grid | None = None
        self._sq = np.empty(0, dtype=np.int32)
        self._rows = np.empty(0, dtype=np.int64)
        self._quantise_min_rows = quantise_min_rows
        self._lock = threading.Lock()
        self.last_candidates = 0  # rows compared exactly by the last single-query search

    @property
    def dim(self) -> int:
        """D, the descriptor size."""
        return self._x.shape[1]

    def __len__(self) -> int:
        return self._n

    def append(self, descriptors: np.ndarray, ids: np.ndarray) -> None:
        """Add (M, D) descriptors (or one (D,)) with their (M,) ids; amortised O(M)."""
        x = _as_matrix(descriptors, self.dim)
        new_ids = _as_ids(np.atleast_1d(ids), x.shape[0])
        with self._lock:
            need = self._n + x.shape[0]
            if need > self._x.shape[0]:
                capacity = max(need, int(self._x.shape[0] * _GROWTH) + 1024)
                self._x = _grow(self._x, self._n, capacity)
                self._ids = _grow(self._ids, self._n, capacity)
            self._x[self._n : need] = x
            self._ids[self._n : need] = new_ids
            self._n = need

    def search(self, query: np.ndarray, k: int = 10) -> tuple[np.ndarray, np.ndarray]:
        """The k nearest stored descriptors of each query, nearest first.

        Args:
            query: (D,) or (Q, D) float descriptors (a (D,) query is Q = 1).
            k: neighbours per query, clipped to N.

        Returns:
            ids (Q, k) int64 and Euclidean distances (Q, k) float32, ascending along k (equal
            distances ordered by id); (Q, 0) arrays when the index is empty.
        """
        if k < 0:
            raise ValueError(f"k must be >= 0, got {k}")
        queries = _as_matrix(query, self.dim)
        with self._lock:
            k = min(k, self._n)
            ids = np.empty((queries.shape[0], k), dtype=np.int64)
            dists = np.empty((queries.shape[0], k), dtype=np.float32)
            if k > 0:
                self._prepare(k)
                for i, q in enumerate(queries):
                    ids[i], dists[i] = self._search_one(q, k)
        return ids, dists

    # ------------------------------------------------------------------ internals

    def _pruning(self, k: int) -> bool:
        """Whether the 8-bit pruning pays off for this index size and k."""
        return (
            self._n >= self._quantise_min_rows
            and 8 * k <= self._n
            and self.dim <= _MAX_QUANTISED_DIM
        )

    def _prepare(self, k: int) -> None:
        """Bring the codes and scratch buffers up to date with the rows (lazily, at search)."""
        if not self._pruning(k):
            return
        if self._grid is None or self._grid.stale(self._n):
            self._grid = _Grid(self._x[: self._n], self._x.shape[0])
        self._grid.extend(self._x, self._n)
        if self._sq.shape[0] < self._x.shape[0]:
            self._sq = np.empty(self._x.shape[0], dtype=np.int32)
            self._rows = np.empty(self._x.shape[0], dtype=np.int64)

    def _search_one(self, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(ids (k,), distances (k,)) of one (D,) float32 query; 1 <= k <= N."""
        if self._pruning(k):
            rows = self._candidates(q, k)
            sq = np.empty(rows.shape[0], dtype=np.float32)
            _sqdist_rows(self._x, rows, q, sq)
        else:
            rows = np.arange(self._n)
            sq = np.empty(self._n, dtype=np.float32)
            if self._n * self.dim < _PARALLEL_MIN_ELEMENTS:
                _sqdist_range(self._x, 0, self._n, q, sq)
            else:
                _sqdist_chunks(self._x, self._n, q, sq, numba.get_num_threads())
        self.last_candidates = rows.shape[0]
        if rows.shape[0] > k:
            keep = np.argpartition(sq, k - 1)[:k]
            rows, sq = rows[keep], sq[keep]
        ids = self._ids[rows]
        order = np.lexsort((ids, sq))
        return ids[order], np.sqrt(sq[order])

    def _candidates(self, q: np.ndarray, k: int) -> np.ndarray:
        """Row indices that can be among the k nearest of q (a superset of them, usually small)."""
        grid = self._grid
        assert grid is not None
        cq, q_norm, q_err = grid.query_codes(q)
        chunks = 4 * numba.get_num_threads()
        n, step, err = self._n, grid.step, grid.err
        sq = self._sq
        best = _coarse_pass(
            grid.codes, grid.norms, err, grid.err_min, n, cq, q_norm, step, k, chunks, sq
        )
        tau = float(np.partition(best.ravel(), k - 1)[k - 1])
        threshold = (tau + 2.0 * q_err) * (1.0 + _SLACK) + _SLACK * step
        m = _lower_bound_below(sq, err, grid.err_max, n, step, threshold, self._rows)
        return self._rows[:m].copy()


# --------------------------------------------------------------------------- benchmark
