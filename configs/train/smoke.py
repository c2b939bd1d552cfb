"""A minute or two on a laptop CPU: the quickstart and the tests. 8 positive + 8 negative pairs
(each divides over 1, 2, 4 or 8 devices); a tiny network at 64 px on a small 64 px dataset
generated into the workdir.

    python train.py --config configs/train/smoke.py --workdir runs/smoke
"""

import ml_collections

from configs.train import paper


def get_config() -> ml_collections.ConfigDict:
    c = paper.get_config()
    c.data.config = "configs/data/smoke.py"  # a data config path, relative to the repository
    # --config.<field>=<value> strings for the data config: 64 px, 3 instances, 6 poses
    c.data.overrides = (
        "--config.crop_size=64",
        "--config.instances_per_class=3",
        "--config.poses_per_object=6",
    )
    c.data.dir = ""  # <workdir>/data
    c.model.crop_size = 64  # pixels: the input's side
    c.model.width = 0.125  # channel multiplier (an eighth of the paper's)
    c.model.resnet_blocks = (1, 1)  # bottlenecks in the two ResNet stages
    c.model.descriptor_dim = 64  # values in the descriptors f and c
    c.model.decoder_features = (64, 64, 32, 32, 16)  # channels of each decoder block (x width)
    c.batch_positive = 8  # positive pairs a step
    c.batch_negative = 8  # negative pairs a step
    c.lr = 1e-3  # Adam's learning rate at step 0
    c.lr_decay_steps = 30  # steps before the learning rate is divided by 10
    c.steps = 40  # steps in all
    c.retrieval_views = 32  # held-out views in the retrieval-accuracy gallery
    c.eval_batches = 1  # held-out pair batches an evaluation averages over
    c.log_every = 5  # steps between metrics.jsonl rows
    c.eval_every = 20  # steps between held-out evaluations
    c.checkpoint_every = 20  # steps between checkpoints
    return c
