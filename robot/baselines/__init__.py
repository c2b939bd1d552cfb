"""Two geometric grasp baselines on a segmented object: GPD-like antipodal and HAF-like height map.

Both work on the object's camera-frame points (N, 3) (metres, OpenCV frame) and the table plane
``(a, b, c, d)`` of :mod:`robot.segmentation` (unit normal towards the camera, so
``n . p + d`` is a point's height above the table). They return :class:`Candidate` grasps in the
gripper convention of docs/design.md section 2 (origin between the fingertips, z = approach, x =
closing, y = z cross x), sorted by score, best first, merged by default with
:func:`dgcmjax.experience.clustering.cluster_grasps` (5 cm / 15 degrees): clusters are ranked by their
members' summed score, as the paper ranks clusters, and each is represented by its best member's
pose and width (``support`` counts the members). Not the members' mean pose: a mean of grasps
fitted at different places is a grasp nobody checked against the cloud and the table, and it
drifts towards wherever more samples fell. ``cluster=False`` returns the raw candidates.

The hand (:class:`HandModel`, defined once here; :class:`dgcmjax.experience.transfer.ClosingRegion` is
reused for the space between the fingers, with these dimensions): two finger boxes, each
``finger_thickness`` (1 cm) along x and ``2 * pad_half_width`` (2 cm) along y, from the palm face
at ``z = -reach`` (5 cm behind the origin) to the fingertips at ``z = +tip`` (1 cm beyond it):
6 cm fingers, within HSR's 0.049-0.094 m, and the same finger sweep as the repository's grasp
annotations (``render.objects.grasps``), so the origin sits between the pads 1 cm short of the
tips, as there; inner pad faces at ``x = +-width / 2``; a palm box
``max_opening + 2 * finger_thickness`` wide behind the palm face. Every candidate passes
:func:`fit_hand`:

- slide back: starting deep (palm face on the sampled surface point), the hand backs off along
  its approach until no cloud point lies behind the palm face within the palm's cross-section
  (the palm and the wrist behind it) and every corner of the fingers and the palm is at least
  ``table_clearance`` above the table (no back-off helps a hand that does not descend: such a
  pose is rejected);
- re-centre: the origin moves along the closing axis to the middle of the cloud points between
  the fingers (within ``max_opening / 2`` of the previous centre); width = their extent +
  ``margin`` (1 cm);
- reject when wider than ``max_opening``, when a cloud point lies inside a finger box, when
  fewer than ``min_points`` points lie between the fingers, or when they span less than
  ``min_grip`` along the approach.

Candidates are searched on the cloud thinned to 5 mm and the survivors re-fitted and checked on
it thinned to 2 mm (:func:`fit_two_pass`), so widths and collisions are those of the dense cloud.
Unseen space (behind the object, table shadows) counts as free: these are single-view baselines.
"""

from robot.baselines.antipodal import antipodal_grasps, pose_quality
from robot.baselines.hand import HAND, Candidate, HandFit, HandModel, fit_hand
from robot.baselines.heightmap import heightmap_grasps

__all__ = [
    "HAND",
    "Candidate",
    "HandFit",
    "HandModel",
    "antipodal_grasps",
    "fit_hand",
    "heightmap_grasps",
    "pose_quality",
]
