"""Inference benchmark: a whole grasp query on the numpy and the JAX path, and retrieval at 1e6.

    python -m dgcmjax.commands.bench_propose [--model M] [--experiences 10000] [--reference DIR] --json PATH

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

``--reference DIR`` (a checkout of another commit: ``git worktree add DIR COMMIT``) replays the
numpy queries with that checkout's code on the same database in a subprocess, right after this
code's, and reports under ``reference`` its ``numpy_ms_per_query``, stages and ``speedup`` (its
time over this code's) and how the proposals agree (:func:`proposal_agreement`).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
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


def proposal_record(result) -> dict:
    """A :class:`~dgcmjax.experience.proposer.ProposalResult`'s outcome as JSON: per retrieved
    experience its proposal (pose, width, score) or failure reason, and the clusters."""
    return {
        "proposals": {
            str(p.experience_id): {
                "T": np.asarray(p.T_cam_grasp).tolist(),
                "width": float(p.width),
                "score": float(p.score),
            }
            for p in result.proposals
        },
        "failures": {str(f.experience_id): f.reason for f in result.failures},
        "clusters": [
            {"T": np.asarray(c.T_cam_grasp).tolist(), "width": float(c.width), "score": c.score}
            for c in result.clusters
        ],
    }


def proposal_agreement(reference: Sequence[dict], records: Sequence[dict]) -> dict:
    """How two codes' :func:`proposal_record` of the same queries agree: ``same_outcomes`` (the
    same experiences proposed and failed, for the same reasons, and as many clusters), then over
    the proposals of the same experience and the clusters of the same rank the largest
    translation difference (mm), rotation angle between them (degrees), width (mm) and score
    difference relative to the reference's."""
    from scipy.spatial.transform import Rotation

    same = True
    dt = dr = dw = ds = 0.0

    def compare(a: dict, b: dict) -> None:
        nonlocal dt, dr, dw, ds
        Ta, Tb = np.asarray(a["T"]), np.asarray(b["T"])
        dt = max(dt, 1e3 * float(np.linalg.norm(Ta[:3, 3] - Tb[:3, 3])))
        turn = Ta[:3, :3].T @ Tb[:3, :3]
        dr = max(dr, float(np.degrees(Rotation.from_matrix(turn).magnitude())))
        dw = max(dw, 1e3 * abs(a["width"] - b["width"]))
        ds = max(ds, abs(a["score"] - b["score"]) / max(abs(a["score"]), 1e-12))

    for a, b in zip(reference, records, strict=True):
        same &= a["failures"] == b["failures"] and a["proposals"].keys() == b["proposals"].keys()
        same &= len(a["clusters"]) == len(b["clusters"])
        for key in a["proposals"].keys() & b["proposals"].keys():
            compare(a["proposals"][key], b["proposals"][key])
        for ca, cb in zip(a["clusters"], b["clusters"], strict=False):
            compare(ca, cb)
    return {
        "same_outcomes": bool(same),
        "max_translation_mm": dt,
        "max_rotation_deg": dr,
        "max_width_mm": dw,
        "max_score_rel": ds,
    }


def replay(model_path: Path, db_dir: Path, queries_path: Path, out_path: Path) -> None:
    """Time numpy queries (an .npz of depth, mask, K stacks) on a database with whatever
    ``dgcmjax`` is importable; write the median, stages and :func:`proposal_record`s as JSON."""
    from dgcmjax.experience.database import ExperienceDB
    from dgcmjax.experience.proposer import GraspProposer

    z = np.load(queries_path)
    queries = list(zip(z["depth"], z["mask"], z["K"], strict=True))
    db = ExperienceDB.open(db_dir)
    ms, stages, results = time_queries(GraspProposer(load_model(model_path, "numpy"), db), queries)
    db.close()
    out = {"ms": ms, "stages": stages, "records": [proposal_record(r) for r in results]}
    out_path.write_text(json.dumps(out))


def run_reference(checkout: Path, model_path: Path, db_dir: Path, queries: list, tmp: Path) -> dict:
    """:func:`replay` with the code of ``checkout`` (its directory first on PYTHONPATH) in a
    subprocess; returns what it wrote."""
    queries_path, out_path = tmp / "queries.npz", tmp / "reference.json"
    np.savez(
        queries_path,
        **{k: np.stack([q[i] for q in queries]) for i, k in enumerate(("depth", "mask", "K"))},
    )
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join([str(checkout), os.environ.get("PYTHONPATH", "")])
    )
    command = [sys.executable, __file__, "--replay", str(db_dir), str(queries_path), str(out_path)]
    subprocess.run([*command, "--model", str(model_path)], env=env, cwd=checkout, check=True)
    return json.loads(out_path.read_text())


def git_commit(directory: Path) -> str:
    """``git rev-parse --short HEAD`` of a checkout ('unknown' outside git; its own, as this file
    also runs on older checkouts)."""
    done = subprocess.run(
        ["git", "-C", str(directory), "rev-parse", "--short", "HEAD"],
        capture_output=True,
        text=True,
    )
    return done.stdout.strip() or "unknown"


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
    parser.add_argument(
        "--reference",
        default=None,
        help="a checkout of another commit (git worktree add DIR COMMIT): compare with its code",
    )
    parser.add_argument(
        "--replay", nargs=3, metavar=("DB", "QUERIES", "OUT"), help=argparse.SUPPRESS
    )
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if args.replay:
        replay(Path(args.model), *(Path(a) for a in args.replay))
        return 0
    reference_dir = None if args.reference is None else Path(args.reference).resolve()
    if reference_dir is not None and not (reference_dir / "dgcmjax").is_dir():
        print(
            f"error: --reference {args.reference} is no checkout of this project (no dgcmjax/ in "
            "it): make one with git worktree add DIR COMMIT",
            file=sys.stderr,
        )
        return 2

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
        reference = None
        if reference_dir is not None:
            try:
                reference = run_reference(
                    reference_dir, model_path, Path(tmp) / "db", queries, Path(tmp)
                )
            except subprocess.CalledProcessError:
                db.close()
                print(
                    f"error: the replay with {reference_dir}'s code failed (its message above): "
                    "pick a commit that reads this database's schema",
                    file=sys.stderr,
                )
                return 1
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
    if reference is not None:
        report["reference"] = {
            "checkout": str(reference_dir),
            "commit": git_commit(reference_dir),
            "numpy_ms_per_query": round(reference["ms"], 2),
            "numpy_stages_ms": reference["stages"],
            "speedup": round(reference["ms"] / numpy_ms, 3),
            **proposal_agreement(reference["records"], [proposal_record(r) for r in numpy_results]),
        }
    print(json.dumps(report, indent=1))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
