"""The paper's synthetic training data (Table 1): about 166k views.

11 procedural classes x 10 instances x 302 poses x 5 scales = 166,100 samples.
"""

import ml_collections

from render.camera import HSR_HEAD


def get_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    c.seed = 0  # every random choice derives from (seed, object, pose)
    # Comma-separated items: a procedural class name (instances_per_class instances each) or
    # PATH:CLASS for a mesh file (OBJ, STL, PLY, GLB).
    c.objects = "can,mug,cup,bottle,bowl,box,clamp,pitcher,fruit,tape,jar"
    c.instances_per_class = 10
    c.poses_per_object = 302
    c.scales_per_pose = 5  # "five scenes are rendered with different scales for each pose"
    c.scale_range = (0.8, 1.5)  # per axis, U(lo, hi)
    c.distance_m = (1.0, 1.7)  # camera to object centre, U(lo, hi)
    c.view_angles_deg = (0.0, 45.0)  # azimuth (not for cylindrical), elevation, roll
    c.image_margin = 0.25  # object centres fall in the central half of the image
    c.camera = ml_collections.ConfigDict(HSR_HEAD.as_dict())  # full-image pinhole, pixels
    c.crop_size = 128  # S: crop side in pixels
    c.crop_extent_m = 0.3  # crop side in metres at the mask centroid
    c.point_spacing_m = 0.005  # spacing of the surface points that define visibility
    c.visibility_tolerance_m = 0.005  # a surface point is visible within this of the depth
    c.depth_resolution_m = 1e-4  # depth is stored as uint16 multiples of this
    c.samples_per_shard = 500
    # zlib level of the shard members; 0 stores them. Packed samples (mask bits + the object's
    # pixels) are ~14 KB and deflate only 1.5x for 0.2 ms a sample on a 2-core CPU.
    c.compress_level = 0
    return c
