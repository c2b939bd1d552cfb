"""The inference bench's backend comparison: by experience, not by rank.

The numpy and JAX backends' descriptors of a query differ by float32 rounding, so two stored
experiences whose distances to the query differ by less than that come back in either order;
comparing decoded VD-NOC by rank then compares two different experiences' predictions (the 0.59
reported from an AMD machine). These tests build such near ties by brute force and check that
``dgcmjax.commands.bench_propose.backend_agreement`` compares per experience id, reports the
neighbour sets on their own, and still flags a ranking that no rounding explains.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from dgcmjax.commands.bench_propose import backend_agreement

D, K, S = 16, 5, 8


@dataclasses.dataclass
class Result:
    """The fields of a ProposalResult the comparison reads."""

    descriptor: np.ndarray
    neighbour_ids: np.ndarray
    neighbour_distances: np.ndarray
    predicted: np.ndarray


def store_with_a_near_tie(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(query (D,), stored descriptors (N, D) float32): rows 0 and 1 lie at distances from the
    query that differ by 1e-7, the nearest two; the rest farther."""
    q = rng.standard_normal(D).astype(np.float32)
    direction = rng.standard_normal((2, D))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    near = q + np.array([[0.5], [0.5 + 1e-7]]) * direction
    far = q + 2.0 + rng.standard_normal((20, D))
    return q, np.concatenate([near, far]).astype(np.float32)


def retrieve(q: np.ndarray, stored: np.ndarray, decoded: np.ndarray, noise: float) -> Result:
    """Brute-force k nearest of ``q`` and each one's decoded VD-NOC (its own image, perturbed by
    ``noise``, as another backend would round it)."""
    d = np.linalg.norm(stored.astype(np.float64) - q, axis=1)
    order = np.argsort(d, kind="stable")[:K]
    rng = np.random.default_rng(int(1e6 * noise))
    predicted = decoded[order] + noise * rng.standard_normal(decoded[order].shape)
    return Result(q, order.astype(np.int64), d[order].astype(np.float32), predicted)


def test_near_tied_neighbours_in_another_order_are_compared_by_id():
    rng = np.random.default_rng(0)
    q, stored = store_with_a_near_tie(rng)
    decoded = rng.uniform(-1, 1, (len(stored), S, S, 3))  # every experience its own prediction
    a = retrieve(q, stored, decoded, noise=0.0)
    # The other backend's descriptor, 1e-6 away (float32 rounding), towards row 1: the tie flips.
    toward = (stored[1] - stored[0]) / np.linalg.norm(stored[1] - stored[0])
    b = retrieve((q + 1e-6 * toward).astype(np.float32), stored, decoded, noise=1e-6)
    assert a.neighbour_ids[:2].tolist() == [0, 1] and b.neighbour_ids[:2].tolist() == [1, 0]
    by_rank = float(np.abs(a.predicted - b.predicted).max())
    assert by_rank > 0.5  # what the bench reported: two experiences' predictions compared
    agreement = backend_agreement([a], [b])
    assert agreement["decoded_max_abs"] < 1e-5 and agreement["descriptor_max_abs"] < 1e-5
    assert agreement["parity_max_abs"] < 1e-5
    assert agreement["neighbour_set_agreement"] == 1.0
    assert agreement["neighbour_order_agreement"] == 0.0
    assert agreement["order_differences_are_ties"] is True


def test_a_ranking_no_rounding_explains_is_flagged():
    """Swapping the nearest and the farthest of the k (distances far apart), or returning an
    experience far beyond the k-th, is a divergence of retrieval, not a tie."""
    rng = np.random.default_rng(1)
    q, stored = store_with_a_near_tie(rng)
    decoded = rng.uniform(-1, 1, (len(stored), S, S, 3))
    a = retrieve(q, stored, decoded, noise=0.0)
    swapped = dataclasses.replace(
        a,
        neighbour_ids=a.neighbour_ids[[K - 1, *range(1, K - 1), 0]],
        neighbour_distances=a.neighbour_distances[[K - 1, *range(1, K - 1), 0]],
        predicted=a.predicted[[K - 1, *range(1, K - 1), 0]],
    )
    report = backend_agreement([a], [swapped])
    assert report["order_differences_are_ties"] is False
    assert report["decoded_max_abs"] == 0.0 and report["neighbour_set_agreement"] == 1.0
    d = np.linalg.norm(stored - q, axis=1)
    farthest = int(np.argmax(d))
    ids = a.neighbour_ids.copy()
    ids[-1] = farthest
    distances = a.neighbour_distances.copy()
    distances[-1] = d[farthest]
    entered = dataclasses.replace(a, neighbour_ids=ids, neighbour_distances=distances)
    report = backend_agreement([a], [entered])
    assert report["order_differences_are_ties"] is False
    assert report["neighbour_set_agreement"] == (K - 1) / K
