"""A minute or two on a laptop CPU: the quickstart and the tests. 8 positive + 8 negative pairs
(each divides over 1, 2, 4 or 8 devices); a tiny network at 64 px on a small 64 px dataset
generated into the workdir."""

import ml_collections

from configs.train import paper


def get_config() -> ml_collections.ConfigDict:
    c = paper.get_config()
    c.data.config = "configs/data/smoke.py"
    c.data.overrides = (
        "--config.crop_size=64",
        "--config.instances_per_class=3",
        "--config.poses_per_object=6",
    )
    c.data.dir = ""  # <workdir>/data
    c.model.crop_size = 64
    c.model.width = 0.125
    c.model.resnet_blocks = (1, 1)
    c.model.descriptor_dim = 64
    c.model.decoder_features = (64, 64, 32, 32, 16)
    c.batch_positive = 8
    c.batch_negative = 8
    c.lr = 1e-3
    c.lr_decay_steps = 30
    c.steps = 40
    c.retrieval_views = 32
    c.eval_batches = 1
    c.log_every = 5
    c.eval_every = 20
    c.checkpoint_every = 20
    return c
