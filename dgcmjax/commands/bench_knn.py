"""Retrieval benchmark: exact k-NN (:class:`dgcmjax.experience.knn.DescriptorIndex`) against
a plain numpy search, on random descriptors.

    python -m dgcmjax.commands.bench_knn [--n 1000000 --dim 256 --k 10 --queries 20]

prints :func:`benchmark_retrieval` as JSON.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable

import numba
import numpy as np

from dgcmjax.experience.knn import DescriptorIndex


def _numpy_search(x: np.ndarray, sq_norms: np.ndarray, q: np.ndarray, k: int) -> np.ndarray:
    """The plain numpy baseline: ids of the k smallest ``|x|^2 - 2 x.q`` (one BLAS gemv)."""
    d = sq_norms - 2.0 * (x @ q)
    top = np.argpartition(d, k - 1)[:k]
    return top[np.argsort(d[top])]


def _timed(
    fn: Callable[[np.ndarray], np.ndarray], queries: np.ndarray
) -> tuple[list[float], list[np.ndarray]]:
    """Per-query wall times (ms) and results of ``fn(q)`` over the rows of ``queries``."""
    times, results = [], []
    for q in queries:
        t = time.perf_counter()
        results.append(fn(q))
        times.append((time.perf_counter() - t) * 1e3)
    return times, results


def benchmark_retrieval(
    n: int = 1_000_000, dim: int = 256, k: int = 10, queries: int = 20, seed: int = 0
) -> dict:
    """Time single-query searches over n random tanh(N(0, 1)) descriptors of size dim.

    Returns a dict: ``n``, ``dim``, ``k``, ``queries``, ``threads``, ``ms_per_query`` (median),
    ``ms_per_query_max``, ``numpy_ms_per_query`` (median of the numpy gemv + argpartition
    baseline in the same process, norms precomputed), ``speedup``, ``candidates_per_query``
    (median rows compared exactly), ``build_s`` (index construction and first search, which codes
    the rows) and ``matches_numpy`` (every query gave the baseline's ids).
    """
    rng = np.random.default_rng(seed)
    x = np.tanh(rng.standard_normal((n, dim), dtype=np.float32))
    qs = np.tanh(rng.standard_normal((queries, dim), dtype=np.float32))
    t = time.perf_counter()
    index = DescriptorIndex(x, np.arange(n), copy=False)
    index.search(qs[0], k)
    build_s = time.perf_counter() - t
    candidates: list[int] = []

    def ours(q: np.ndarray) -> np.ndarray:
        ids = index.search(q, k)[0][0]
        candidates.append(index.last_candidates)
        return ids

    ms, found = _timed(ours, qs)
    sq_norms = np.einsum("ij,ij->i", x, x)
    _numpy_search(x, sq_norms, qs[0], k)
    base_ms, expected = _timed(lambda q: _numpy_search(x, sq_norms, q, k), qs)
    median, base = statistics.median(ms), statistics.median(base_ms)
    return {
        "n": n,
        "dim": dim,
        "k": k,
        "queries": queries,
        "threads": numba.get_num_threads(),
        "ms_per_query": round(median, 3),
        "ms_per_query_max": round(max(ms), 3),
        "numpy_ms_per_query": round(base, 3),
        "speedup": round(base / median, 2),
        "candidates_per_query": int(statistics.median(candidates)),
        "build_s": round(build_s, 3),
        "matches_numpy": all(np.array_equal(a, b) for a, b in zip(found, expected, strict=True)),
    }


def main(argv: list[str] | None = None) -> None:
    """``python -m dgcmjax.commands.bench_knn``: print :func:`benchmark_retrieval` as one JSON
    line."""
    parser = argparse.ArgumentParser(
        prog="python -m dgcmjax.commands.bench_knn",
        description="Benchmark exact descriptor retrieval.",
    )
    parser.add_argument("--n", type=int, default=1_000_000, help="stored descriptors")
    parser.add_argument("--dim", type=int, default=256, help="descriptor size")
    parser.add_argument("--k", type=int, default=10, help="neighbours per query")
    parser.add_argument("--queries", type=int, default=20, help="timed single queries")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    print(json.dumps(benchmark_retrieval(args.n, args.dim, args.k, args.queries, args.seed)))


if __name__ == "__main__":
    main()
