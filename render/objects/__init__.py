"""The object library: procedural YCB-like objects and user mesh files, in a canonical frame,
with even surface samples and canonical grasp annotations.

Public API:
    GraspAnnotation, ObjectModel: the data types (`render.objects.model`).
    procedural_classes(), make_procedural(class_name, instance, seed, point_spacing).
    load_mesh_file(path, class_name, point_spacing, units).
    parse_objects(spec, instances_per_class, seed, point_spacing): the config's `objects` string.
    grasps_at_scale(grasps, scale): grasps of a per-axis scaled object.
    ObjectSpecError, MeshFileError: the library's errors (both ValueError).
    MAX_GRASP_WIDTH, GRASP_MARGIN: gripper opening and grasp clearance, metres.
"""

from render.objects.grasps import GRASP_MARGIN, MAX_GRASP_WIDTH, grasps_at_scale
from render.objects.meshfile import load_mesh_file
from render.objects.model import GraspAnnotation, MeshFileError, ObjectModel, ObjectSpecError
from render.objects.procedural import make_procedural, procedural_classes
from render.objects.spec import parse_objects

__all__ = [
    "GRASP_MARGIN",
    "MAX_GRASP_WIDTH",
    "GraspAnnotation",
    "MeshFileError",
    "ObjectModel",
    "ObjectSpecError",
    "grasps_at_scale",
    "load_mesh_file",
    "make_procedural",
    "parse_objects",
    "procedural_classes",
]
