"""Inference benchmark: a whole grasp query on the numpy and the JAX path, and retrieval at 1e6.

    python -m dgcmjax.commands.bench_propose [--model M] [--experiences 10000] --json PATH

Builds an on-disk experience database of ``--experiences`` rows (rendered views of every
procedural class with their top grasps, each with its four rotated duplicates), then times
queries on fresh views: preprocess, encode, retrieve the 10 nearest, decode them, transfer and
cluster. Prints and writes ``numpy_ms_per_query`` and ``jax_ms_per_query`` (medians, one
warm-up query each), their stages, ``retrieval_ms_1e6`` (exact kNN over 1e6 random 256-d
descriptors), the backends' agreement (:func:`backend_agreement`: ``parity_max_abs`` over the
queries' descriptors and the VD-NOC decoded for the same experience, ``neighbour_set_agreement``,
``neighbour_order_agreement``, ``order_differences_are_ties``) and ``numpy_module``.

The backends' descriptors of a query differ by float32 rounding (about 1e-6), so two stored
experiences whose distances to it differ by less than that may come back in either order, or
trade the k-th place: decoded VD-NOC is compared per experience id, never by rank (by rank, a
swapped pair compares two experiences' predictions, 0.59 apart, as reported from an AMD
machine), and the neighbour sets are reported on their own.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from dgcmjax.experience.offline import RandomViews
from dgcmjax.network.bundled import BUNDLED_MODEL
from dgcmjax.network.loading import NUMPY_MODULE, load_model, model_fingerprint
from render.camera import HSR_HEAD
from render.objects import make_procedural, procedural_classes


def build_database(directory: Path, model, model_path: Path, rows: int, source: RandomViews):
    from dgcmjax.experience.database import ExperienceDB

    db = ExperienceDB.create(
        directory,
        model_fingerprint=model_fingerprint(model_path),
        descriptor_dim=model.config.descriptor_dim,
        crop_size=model.config.crop_size,
    )
    groups = -(-rows // 5)
    for g in tqdm(range(groups), desc="experiences", unit="group"):
        v = source.view(g)
        db.add_group(v.experience_group(model, source="bench"))
    return db


def time_queries(proposer, queries) -> tuple[float, dict[str, float], list]:
    proposer.propose(*queries[0])  # warm-up (compilation for JAX)
    totals, stages, results = [], {}, []
    for depth, mask, K in queries:
        t = time.perf_counter()
        result = proposer.propose(depth, mask, K)
        totals.append((time.perf_counter() - t) * 1e3)
        results.append(result)
        for name, ms in result.timings_ms.items():
            stages.setdefault(name, []).append(ms)
    return (
        statistics.median(totals),
        {name: round(statistics.median(v), 2) for name, v in stages.items()},
        results,
    )


def backend_agreement(results_a: Sequence, results_b: Sequence) -> dict[str, float | bool]:
    """How two backends' :class:`~dgcmjax.experience.proposer.ProposalResult` of the same
    queries agree.

    Returns:
        ``descriptor_max_abs``: max |f_a - f_b| over the queries' descriptors.
        ``decoded_max_abs``: max |V_a - V_b| of the VD-NOC decoded for the same experience id
        (those both retrieved). ``parity_max_abs``: the larger of the two.
        ``neighbour_set_agreement``: mean over queries of |ids_a & ids_b| / k.
        ``neighbour_order_agreement``: fraction of queries with the very same ranking.
        ``order_differences_are_ties``: every difference of rank or membership is one the
        descriptors' difference allows. With delta = ||f_a - f_b||, the triangle inequality
        bounds each distance's change by delta, so two experiences can swap only when their
        distances (by a) differ by at most 2 delta, and one can enter b's k nearest only within
        2 delta of a's k-th distance; False means the retrieval itself diverged.
    """
    descriptor = decoded = 0.0
    overlaps, same_order, ties = [], 0, True
    for a, b in zip(results_a, results_b, strict=True):
        descriptor = max(descriptor, float(np.abs(a.descriptor - b.descriptor).max()))
        ids_a = [int(i) for i in a.neighbour_ids]
        ids_b = [int(i) for i in b.neighbour_ids]
        row_b = {i: k for k, i in enumerate(ids_b)}
        for k, i in enumerate(ids_a):
            if i in row_b:
                gap = np.abs(a.predicted[k] - b.predicted[row_b[i]])
                decoded = max(decoded, float(gap.max()) if gap.size else 0.0)
        overlaps.append(len(set(ids_a) & set(ids_b)) / max(len(ids_a), 1))
        same_order += ids_a == ids_b
        ties &= _differences_are_ties(a, b)
    return {
        "parity_max_abs": max(descriptor, decoded),
        "descriptor_max_abs": descriptor,
        "decoded_max_abs": decoded,
        "neighbour_set_agreement": float(np.mean(overlaps)) if overlaps else 1.0,
        "neighbour_order_agreement": same_order / max(len(overlaps), 1),
        "order_differences_are_ties": bool(ties),
    }


def _differences_are_ties(a, b) -> bool:
    """Whether b's ranking differs from a's only where a's distances allow it
    (:func:`backend_agreement`), up to the float32 rounding of the distances themselves (a sum
    of D squares: within D * 2^-24 of their size, each)."""
    delta = float(np.linalg.norm(np.asarray(a.descriptor, np.float64) - b.descriptor))
    d_a = {int(i): float(d) for i, d in zip(a.neighbour_ids, a.neighbour_distances, strict=True)}
    if not d_a:
        return len(b.neighbour_ids) == 0
    kth = max(d_a.values())
    rounding = 2 * len(a.descriptor) * 2.0**-24 * kth
    ranked_b = [int(i) for i in b.neighbour_ids]
    for k, i in enumerate(ranked_b):
        if i not in d_a:
            # i displaced one of a's, whose distance by b is at most kth + delta.
            if float(b.neighbour_distances[k]) > kth + delta + rounding:
                return False
            continue
        for j in ranked_b[k + 1 :]:  # b ranks i before j: a may have j before i only in a tie
            if j in d_a and d_a[i] - d_a[j] > 2 * delta + rounding:
                return False
    return True


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m dgcmjax.commands.bench_propose",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument(
        "--model", default=str(BUNDLED_MODEL), help="model file (default: the bundled one)"
    )
    parser.add_argument("--experiences", type=int, default=10_000, help="database rows")
    parser.add_argument("--queries", type=int, default=20)
    parser.add_argument("--retrieval-rows", type=int, default=1_000_000)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)

    from dgcmjax.commands.bench_knn import benchmark_retrieval
    from dgcmjax.experience.proposer import GraspProposer

    model_path = Path(args.model)
    numpy_model = load_model(model_path, "numpy")
    jax_model = load_model(model_path, "jax")
    library = [make_procedural(c, i, seed=0) for c in procedural_classes() for i in range(2)]
    source = RandomViews([o for o in library if any(g.kind == "top" for g in o.grasps)], seed=0)
    with tempfile.TemporaryDirectory() as tmp:
        db = build_database(Path(tmp) / "db", numpy_model, model_path, args.experiences, source)
        queries = []
        for q in range(args.queries + 1):
            v = source.view(7919 * q + 13)
            queries.append((v.depth, v.mask, HSR_HEAD.K))
        numpy_ms, numpy_stages, numpy_results = time_queries(
            GraspProposer(numpy_model, db), queries
        )
        jax_ms, jax_stages, jax_results = time_queries(GraspProposer(jax_model, db), queries)
        rows = len(db)
        db.close()
    agreement = backend_agreement(numpy_results, jax_results)
    retrieval = benchmark_retrieval(n=args.retrieval_rows)
    report = {
        "model": str(model_path),
        "experiences": rows,
        "queries": args.queries,
        "numpy_ms_per_query": round(numpy_ms, 2),
        "numpy_stages_ms": numpy_stages,
        "jax_ms_per_query": round(jax_ms, 2),
        "jax_stages_ms": jax_stages,
        "retrieval_ms_1e6": round(float(retrieval["ms_per_query"]), 2),
        "retrieval": retrieval,
        **agreement,
        "numpy_module": NUMPY_MODULE,
        "proposals_per_query": statistics.median(len(r.proposals) for r in numpy_results),
    }
    print(json.dumps(report, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
