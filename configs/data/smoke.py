"""A few hundred samples in seconds: tests, the quickstart, trying things out.

The command that generates it:

    python -m render.generate --config configs/data/smoke.py --out data/smoke
"""

import ml_collections

from configs.data import paper


def get_config() -> ml_collections.ConfigDict:
    c = paper.get_config()
    c.objects = "can,mug,box,bottle"  # comma-separated class names (or PATH:CLASS meshes)
    c.instances_per_class = 2  # procedural instances of each class name
    c.poses_per_object = 8  # poses an instance: 4 classes x 2 instances x 8 x 5 scales = 320
    c.samples_per_shard = 64  # samples in one shard file
    return c
