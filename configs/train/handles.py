"""A DGCM-Net at the paper's 128 px crop that trains on a 2-core CPU in about 100 minutes.

Made for semantic (handle) grasps, which the 64 px model does not resolve: 128 px crops at quarter
width, ResNet stages of 2 + 2 bottlenecks, 25 + 25 pairs, 6,000 steps of Adam 1e-3 divided by 10
for the last fifth (about 53 pairs/s here). Data: configs/data/small.py rendered at 128 px.
"""

import ml_collections

from configs.train import small


def get_config() -> ml_collections.ConfigDict:
    c = small.get_config()
    c.data.overrides = ("--config.crop_size=128",)
    c.data.dir = "data/small128"
    c.model.crop_size = 128
    c.model.width = 0.25
    c.steps = 6000
    c.lr_decay_steps = 4800
    return c
