"""The paper's synthetic training data (Table 1): about 166k views.

11 procedural classes x 10 instances x 302 poses x 5 scales = 166,100 samples.

    python -m render.generate --config configs/data/paper.py --out data/paper
"""

import ml_collections

from render.camera import HSR_HEAD


def get_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.seed = 0  # integer; every random choice derives from (seed, object, pose)
    # Comma-separated items: a procedural class name (instances_per_class instances each) or
    # PATH:CLASS for a mesh file (OBJ, STL, PLY, GLB).
    c.objects = "can,mug,cup,bottle,bowl,box,clamp,pitcher,fruit,tape,jar"
    c.instances_per_class = 10  # procedural instances of each class name in objects
    c.poses_per_object = 302  # random object poses per instance
    # samples a pose, each at its own scale ("five scenes are rendered with different scales for
    # each pose")
    c.scales_per_pose = 5
    c.scale_range = (0.8, 1.5)  # scale factor per axis (unitless), U(lo, hi)
    c.distance_m = (1.0, 1.7)  # metres, camera to object centre, U(lo, hi)
    c.view_angles_deg = (0.0, 45.0)  # degrees: azimuth (not for cylindrical), elevation, roll
    c.image_margin = 0.25  # fraction of the image kept free at each border: centres fall inside
    c.camera = ml_collections.ConfigDict(HSR_HEAD.as_dict())  # full-image pinhole, pixels
    c.crop_size = 128  # pixels: S, the crop's side
    c.crop_extent_m = 0.3  # metres: the crop's side at the mask centroid
    c.point_spacing_m = 0.005  # metres between the surface points that define visibility
    c.visibility_tolerance_m = 0.005  # metres: a surface point is visible within this of the depth
    c.depth_resolution_m = 1e-4  # metres: depth is stored as uint16 multiples of this
    c.samples_per_shard = 500  # samples in one shards/NNNNN.zip
    # zlib level (0-9) of the shard members; 0 stores them. Packed samples (mask bits + the
    # object's pixels) are ~14 KB and deflate only 1.5x for 0.2 ms a sample on a 2-core CPU.
    c.compress_level = 0
    return c
