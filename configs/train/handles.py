"""A DGCM-Net at the paper's 128 px crop that trains on a 2-core CPU in about 105 minutes.

Made for semantic (handle) grasps, which the 64 px model does not resolve: 128 px crops at quarter
width, ResNet stages of 2 + 2 bottlenecks, 25 + 25 pairs, 6,000 steps of Adam 1e-3 divided by 10
for the last fifth (0.95 steps/s here). Data: configs/data/small.py rendered at 128 px.
Exported with float16 kernels it is dgcmjax/models/handles128.npz.

    python train.py --config configs/train/handles.py --workdir runs/handles
"""

import ml_collections

from configs.train import small


def get_config() -> ml_collections.ConfigDict:
    c = small.get_config()
    c.data.overrides = ("--config.crop_size=128",)  # the data config's fields: 128 px crops
    c.data.dir = "data/small128"  # a directory, relative to the repository
    c.model.crop_size = 128  # pixels: the input's side
    c.model.width = 0.25  # channel multiplier (a quarter of the paper's)
    c.steps = 6000  # steps in all
    c.lr_decay_steps = 4800  # steps before the learning rate is divided by 10
    return c
