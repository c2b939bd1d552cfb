"""A minute of trials: two classes, one instance, two poses (tests, trying things out)."""

import ml_collections

from configs.trials import paper


def get_config() -> ml_collections.ConfigDict:
    c = paper.get_config()
    c.objects = "can,mug"
    c.target_instances = (5,)
    c.poses_per_object = 2
    c.experience_instances = (0,)
    c.experience_views = 1
    c.experience_trials = 0
    c.incremental_objects = "jar"
    c.incremental_attempts = 3
    return c
