"""The learning-rate schedule: the paper's step decay, analytically."""

import ml_collections
import numpy as np

from dgcmjax.training.train_step import learning_rate


def test_the_rate_is_divided_by_the_factor_at_every_decay_boundary_and_only_there():
    config = ml_collections.ConfigDict({"lr": 1e-4, "lr_decay_factor": 10.0, "lr_decay_steps": 7})
    schedule = learning_rate(config)
    steps = np.arange(0, 100)
    got = np.array([float(schedule(s)) for s in steps])
    expected = 1e-4 * 0.1 ** (steps // 7)
    np.testing.assert_allclose(got, expected, rtol=1e-6)  # float32 powers: a few ulps
    assert got[6] == got[0] and got[7] < got[6]  # the step at a boundary takes the new rate
