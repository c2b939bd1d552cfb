"""The benchmark's FLOP accounting against the network's own arrays."""

import jax
import numpy as np
from conftest import REPO

from configs.loader import load_config
from dgcmjax.network.conv import subpixel_kernel, subpixel_taps
from dgcmjax.training.throughput import structural_zero_flops


def test_structural_zeros_are_the_zero_entries_of_the_dense_subpixel_kernel():
    """The count's zero fraction, k^2 of (s D)^2 taps, is the share of exact zeros in the dense
    kernel the layer really multiplies by (a random transposed kernel has no zeros of its own)."""
    k, s = 5, 2
    taps, _ = subpixel_taps(k, s)
    D = taps.shape[1]
    kernel = jax.random.normal(jax.random.key(0), (k, k, 3, 4)) + 10.0
    dense = np.asarray(subpixel_kernel(kernel, tuple(map(tuple, taps.tolist()))))
    assert dense.shape == (D, D, 3, s * s * 4)
    assert np.mean(dense == 0) == 1 - k * k / (s * D) ** 2
    # The paper network: the decoder's zero taps are about a ninth of a step's FLOPs.
    config = load_config(REPO / "configs" / "train" / "paper_gpu.py", [])
    pairs = config.batch_positive + config.batch_negative
    assert 1.5e9 < structural_zero_flops(config) / pairs < 2.2e9  # of 16.4 GFLOP a pair
