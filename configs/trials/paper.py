"""The paper's robot protocol (Table 2) in simulation: 7 classes x 3 instances x 5 poses."""

import ml_collections


def get_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    # Trial targets: class names (instances below) or PATH:CLASS mesh files, as the data config.
    c.objects = "box,can,bottle,mug,cup,bowl,clamp"
    c.target_instances = (
        5,
        6,
        7,
    )  # never trained on (configs/data/small.py renders 0-5, holds out 5)
    c.poses_per_object = 5  # random stable poses per target; the same seeds for every method
    c.library_seed = 0  # procedural library seed (the bundled model's data used 0)
    c.seed = 0  # trial seeds derive from it
    c.depth_noise = True  # head-camera views through the sensor model (robot/sensor.py)
    # Share of a grasp transfer's rotation fit that the correspondences between the fingers
    # carry (None: all correspondences weigh the same; dgcmjax.experience.transfer).
    c.transfer_roi_share = 0.5
    c.transfer_object_icp = True  # refine a transfer's rotation by ICP of the whole object
    c.max_candidates = 10  # ranked proposals checked for reach and collision before giving up
    # Prior experience for dgcm / fused: annotated views of other instances (never targets).
    c.experience_instances = (0, 1, 2)
    c.experience_views = 2  # annotated head-camera views stored per experience instance
    c.experience_grasps = "top,side"  # annotation kinds stored per view (each its own experience)
    c.experience_trials = 3  # baseline trials per experience instance; successes are stored
    c.experience_baseline = "antipodal"
    c.verify_annotations = True  # store an annotated grasp only if executing it holds the object
    # Offline experiments (evaluate.py offline): head-camera views with canonical top grasps.
    c.offline_objects = "can,mug,cup,bottle"
    # Incremental learning (evaluate.py incremental): classes absent from the database.
    c.incremental_objects = "pitcher,jar,tape"
    c.incremental_instances = (5,)
    c.incremental_attempts = 12
    # The baseline until DGCM-Net takes over: antipodal (the paper's GPD); the height map where
    # it proposes nothing (a flat tape roll).
    c.incremental_baseline = "antipodal,heightmap"
    c.switch_distance = 0.9  # use DGCM-Net once the nearest feature distance is below this
    # Semantic grasping (evaluate.py semantic): handle grasps of the target mugs, other mugs'
    # as experience; 3 mugs x 16 queries = 48 handle-visible queries. About 70 % of views show
    # the handle, with ideal depth or through the sensor model (40 views suffice); a sensor that
    # loses handles (the first sensor model: 5 of 36) makes the views double until 18 do.
    c.semantic_views_per_mug = 40
    c.semantic_max_views_per_mug = 320
    c.semantic_experiences_per_mug = 2
    c.semantic_queries_per_mug = 16
    # Store each handle experience mirrored as well (a mug is symmetric in its handle's plane:
    # the mirrored view shows the handle on the other side, as a second annotation would).
    c.semantic_mirror_experiences = True
    return c
