"""A minute of trials: two classes, one instance, two poses (tests, trying things out).

The trials of one method:

    python evaluate.py trials --config configs/trials/smoke.py --method dgcm --out runs/smoke-trials
"""

import ml_collections

from configs.trials import paper


def get_config() -> ml_collections.ConfigDict:
    c = paper.get_config()
    c.objects = "can,mug"  # comma-separated class names
    c.target_instances = (5,)  # instance indices of each class tried
    c.poses_per_object = 2  # random stable poses per target
    c.experience_instances = (0,)  # instance indices of each class stored as prior experience
    c.experience_views = 1  # annotated head-camera views per experience instance
    c.experience_trials = 0  # baseline trials per experience instance
    c.incremental_objects = "jar"  # comma-separated class names
    c.incremental_attempts = 3  # attempts an object at least
    # bool: store failed attempts and try their repeats last (paper.py's default; the smoke
    # incremental test counts the stored groups as successes)
    c.learn_from_failures = False
    return c
