"""The paper's robot protocol (Table 2) in simulation: 7 classes x 3 instances x 5 poses.

The trials of one method (evaluate.py incremental, offline and semantic take the same --config
and --out):

    python evaluate.py trials --config configs/trials/paper.py --method dgcm --out runs/trials
"""

import ml_collections


def get_config() -> ml_collections.ConfigDict:
    c = ml_collections.ConfigDict()
    # Trial targets: class names (instances below) or PATH:CLASS mesh files, as the data config.
    c.objects = "box,can,bottle,mug,cup,bowl,clamp"
    # Instance indices of each class tried: never trained on (configs/data/small.py renders 0-5,
    # holds out 5).
    c.target_instances = (
        5,
        6,
        7,
    )
    c.poses_per_object = 5  # random stable poses per target; the same seeds for every method
    c.library_seed = 0  # integer: procedural library seed (the bundled model's data used 0)
    c.seed = 0  # integer: trial seeds derive from it
    c.depth_noise = True  # bool: head-camera views through the sensor model (robot/sensor.py)
    # Fraction (0-1) of a grasp transfer's rotation fit that the correspondences between the
    # fingers carry (None: all correspondences weigh the same; dgcmjax.experience.transfer).
    c.transfer_roi_share = 0.5
    c.transfer_object_icp = True  # bool: refine a transfer's rotation by ICP of the whole object
    c.max_candidates = 10  # ranked proposals checked for reach and collision before giving up
    # bool: segmentation keeps the object's bottom 6 mm, the contact band's points under its
    # cluster (robot/footprint.py), in trials, prior experience and clutter attempts alike.
    c.keep_bottom = False
    # Prior experience for dgcm / fused: annotated views of other instances (never targets).
    c.experience_instances = (0, 1, 2)  # instance indices of each class
    c.experience_views = 2  # annotated head-camera views stored per experience instance
    c.experience_grasps = "top,side"  # annotation kinds stored per view (each its own experience)
    c.experience_trials = 3  # baseline trials per experience instance; successes are stored
    c.experience_baseline = "antipodal"  # the method of those trials
    c.verify_annotations = True  # bool: store an annotated grasp only if executing it holds
    # Offline experiments (evaluate.py offline): head-camera views with canonical top grasps.
    c.offline_objects = "can,mug,cup,bottle"  # comma-separated class names
    # Incremental learning (evaluate.py incremental): classes absent from the database.
    c.incremental_objects = "pitcher,jar,tape"  # comma-separated class names
    c.incremental_instances = (5,)  # instance indices of each class
    c.incremental_attempts = 12  # attempts an object at least
    # bool: every attempt on an object starts from its first attempt's pose and sensor noise (a
    # hard object retried where it lies), instead of a new pose each attempt
    c.incremental_same_pose = False
    # The baseline until DGCM-Net takes over: antipodal (the paper's GPD); the height map where
    # it proposes nothing (a flat tape roll).
    c.incremental_baseline = "antipodal,heightmap"
    # Descriptor distance (unitless): use DGCM-Net once the nearest feature distance is below this
    c.switch_distance = 0.9
    # bool: store each failed attempt as a negative experience and try the candidates that repeat
    # a stored failure last (dgcmjax.experience.failures: within 1.5 cm and 20 degrees of one
    # carried onto the view from a failed view within descriptor distance 0.9).
    c.learn_from_failures = False
    # Semantic grasping (evaluate.py semantic): handle grasps of the target mugs, other mugs'
    # as experience; 3 mugs x 16 queries = 48 handle-visible queries. About 70 % of views show
    # the handle, with ideal depth or through the sensor model (40 views suffice); a sensor that
    # loses handles (the first sensor model: 5 of 36) makes the views double until 18 do.
    c.semantic_views_per_mug = 40  # views rendered a mug at first
    c.semantic_max_views_per_mug = 320  # views a mug at most, doubling from the above
    c.semantic_experiences_per_mug = 2  # handle-visible views a mug stored as experience
    c.semantic_queries_per_mug = 16  # handle-visible views a mug used as queries
    # Store each handle experience mirrored as well (a mug is symmetric in its handle's plane:
    # the mirrored view shows the handle on the other side, as a second annotation would).
    c.semantic_mirror_experiences = True  # bool
    return c
