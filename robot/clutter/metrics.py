"""The clutter benchmark's figures from episode records: grasp success rate (GSR = successful
grasps / attempts) and declutter rate (DR = objects removed / objects), per scene kind; and how
DGCM-Net's retrieval holds up under occlusion (nearest feature distance in clutter against the
same object seen alone)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable

import numpy as np


def clutter_table(records: Iterable[dict]) -> dict:
    """{"gsr", "dr", "scenes", "attempts", "successes", "objects", "removed", "fell", "ends":
    {END: scenes}, "failures": {REASON: attempts}, "not_laid_out"} of episode records
    (``EpisodeRecord`` rows); rates are 0.0 when there is nothing to divide. A scene that could
    not be laid out (ended 'error' before any attempt; the same scene for every method) counts
    in ``not_laid_out`` only."""
    every = list(records)
    rows = [r for r in every if r["attempts"] or r["ended"] != "error"]
    attempts = [a for r in rows for a in r["attempts"]]
    successes = sum(bool(a["success"]) for a in attempts)
    objects = sum(len(r["objects"]) for r in rows)
    removed = sum(len(r["removed"]) for r in rows)
    return {
        "gsr": successes / len(attempts) if attempts else 0.0,
        "dr": removed / objects if objects else 0.0,
        "scenes": len(rows),
        "attempts": len(attempts),
        "successes": successes,
        "objects": objects,
        "removed": removed,
        "fell": sum(len(r["fell"]) for r in rows),
        "ends": dict(Counter(r["ended"] for r in rows)),
        "failures": dict(Counter(a["reason"] for a in attempts if not a["success"])),
        "not_laid_out": len(every) - len(rows),
    }


def occlusion_table(records: Iterable[dict], isolated: dict[str, float]) -> dict:
    """DGCM-Net's nearest feature distance in clutter against alone: over the executed attempts
    whose ``nearest_distance`` is known, the median of the clutter distances, the median of
    their targets' ``isolated`` distances (object id -> distance of the object alone on the
    table), the median ratio clutter / alone, and the GSR of those attempts."""
    pairs = [
        (a["nearest_distance"], isolated[a["target"]], bool(a["success"]))
        for r in records
        for a in r["attempts"]
        if a.get("nearest_distance") is not None and a.get("target") in isolated
    ]
    if not pairs:
        return {"attempts": 0}
    clutter, alone, success = (np.array(v, dtype=np.float64) for v in zip(*pairs, strict=True))
    return {
        "attempts": len(pairs),
        "clutter_median": float(np.median(clutter)),
        "isolated_median": float(np.median(alone)),
        "ratio_median": float(np.median(clutter / alone)),
        "gsr": float(success.mean()),
    }


def format_clutter(summary: dict, kinds: Iterable[str]) -> str:
    """The summary's GSR / DR table as text, one row a scene kind."""
    lines = [f"{'method':24s} {'kind':7s} {'scenes':>6s} {'attempts':>8s} {'GSR':>6s} {'DR':>6s}"]
    for kind in kinds:
        t = summary[kind]
        lines.append(
            f"{summary['method']:24s} {kind:7s} {t['scenes']:6d} {t['attempts']:8d} "
            f"{t['gsr']:6.2f} {t['dr']:6.2f}"
        )
    return "\n".join(lines)
