"""A DGCM-Net that trains to useful quality on a 2-core CPU in about 75 minutes.

64 px crops, half width, ResNet stages of 2 + 2 bottlenecks; the paper's batch of 25 + 25 pairs,
8,000 steps of Adam 1e-3 divided by 10 for the last fifth. Data: configs/data/small.py.
Exported with float16 kernels (``dgcmjax.commands.export_model --kernels float16``) it is the
bundled model. Quarter width (``--config.model.width=0.25``) trains in half the time to slightly
worse held-out metrics (docs/results.md, docs/performance.md).
"""

import ml_collections

from configs.train import paper


def get_config() -> ml_collections.ConfigDict:
    c = paper.get_config()
    c.data.config = "configs/data/small.py"
    c.data.overrides = ()
    c.data.dir = "data/small"
    c.model.crop_size = 64
    c.model.width = 0.5
    c.model.resnet_blocks = (2, 2)
    c.model.descriptor_dim = 256
    c.model.decoder_features = (256, 128, 64, 64, 32)
    c.batch_positive = 25
    c.batch_negative = 25
    c.lr = 1e-3
    c.steps = 8000
    c.lr_decay_steps = 6400
    c.retrieval_views = 256
    c.eval_batches = 4
    c.log_every = 25
    c.eval_every = 500
    c.checkpoint_every = 250
    return c
