"""A DGCM-Net that trains to useful quality on a 2-core CPU in about 65 minutes.

64 px crops, half width, ResNet stages of 2 + 2 bottlenecks; the paper's batch of 25 + 25 pairs,
8,000 steps of Adam 1e-3 divided by 10 for the last fifth. Data: configs/data/small.py.
Exported with float16 kernels (``dgcmjax.commands.export_model --kernels float16``) it is the
bundled model. Quarter width (``--config.model.width=0.25``) trains in half the time to slightly
worse held-out metrics.

    python train.py --config configs/train/small.py --workdir runs/small
"""

import ml_collections

from configs.train import paper


def get_config() -> ml_collections.ConfigDict:
    c = paper.get_config()
    c.data.config = "configs/data/small.py"  # a data config path, relative to the repository
    c.data.overrides = ()  # --config.<field>=<value> strings for the data config
    c.data.dir = "data/small"  # a directory, relative to the repository
    c.model.crop_size = 64  # pixels: the input's side
    c.model.width = 0.5  # channel multiplier (half the paper's)
    c.model.resnet_blocks = (2, 2)  # bottlenecks in the two ResNet stages
    c.model.descriptor_dim = 256  # values in the descriptors f and c
    c.model.decoder_features = (256, 128, 64, 64, 32)  # channels of each decoder block (x width)
    c.batch_positive = 25  # positive pairs a step
    c.batch_negative = 25  # negative pairs a step
    c.lr = 1e-3  # Adam's learning rate at step 0
    c.steps = 8000  # steps in all
    c.lr_decay_steps = 6400  # steps before the learning rate is divided by 10
    c.retrieval_views = 256  # held-out views in the retrieval-accuracy gallery
    c.eval_batches = 4  # held-out pair batches an evaluation averages over
    c.log_every = 25  # steps between metrics.jsonl rows
    c.eval_every = 500  # steps between held-out evaluations
    c.checkpoint_every = 250  # steps between checkpoints
    return c
