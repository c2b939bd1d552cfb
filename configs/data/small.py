"""Training data for configs/train/small.py: all 11 classes at 64 px (19,800 views, ~1 min)."""

import ml_collections

from configs.data import paper


def get_config() -> ml_collections.ConfigDict:
    c = paper.get_config()
    c.instances_per_class = 6  # 5 train + 1 held out per class
    c.poses_per_object = 60
    c.crop_size = 64
    c.samples_per_shard = 500
    return c
