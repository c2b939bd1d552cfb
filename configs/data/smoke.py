"""A few hundred samples in seconds: tests, the quickstart, trying things out."""

import ml_collections

from configs.data import paper


def get_config() -> ml_collections.ConfigDict:
    c = paper.get_config()
    c.objects = "can,mug,box,bottle"
    c.instances_per_class = 2
    c.poses_per_object = 8  # 4 classes x 2 instances x 8 poses x 5 scales = 320 samples
    c.samples_per_shard = 64
    return c
