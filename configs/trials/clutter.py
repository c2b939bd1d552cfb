"""The clutter-removal benchmark: 20 scenes of each kind (pile, packed), 5 held-out objects each.

The benchmark of one method (dgcm, antipodal, heightmap, fused or your own PATH.py:FUNCTION):

    python evaluate.py clutter --config configs/trials/clutter.py --method dgcm \\
        --out runs/clutter --json clutter-dgcm.json

The protocol's other fields (objects, instances, seeds, sensor model, transfer settings, the
prior experience DGCM-Net starts from) are the single-object protocol's, configs/trials/paper.py.
"""

import ml_collections

from configs.trials import paper


def get_config() -> ml_collections.ConfigDict:
    c = paper.get_config()
    c.kinds = "pile,packed"  # comma-separated scene kinds: pile (dropped), packed (upright)
    c.scenes = 20  # scenes of each kind; the same objects, layouts and seeds for every method
    c.objects_per_scene = 5  # objects in a scene (N), drawn from objects at target_instances
    c.area = (0.3, 0.3)  # (x, y) side lengths in metres of the square the objects lie in
    c.max_failures = 2  # an episode ends after this many failed attempts in a row ...
    c.extra_attempts = 2  # ... or after N + this many attempts, or when the table is clear
    # How the robot segments the scene: "depth" (table plane, then every cluster, from depth
    # alone; touching objects merge) or "simulator" (the simulator's instance masks).
    c.segmentation = "depth"
    return c
