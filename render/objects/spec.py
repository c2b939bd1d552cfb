"""Parsing of the config's `objects` string into library objects.

Grammar: comma-separated items, whitespace around items stripped, empty items ignored. An item is
either a procedural class name (case-insensitive; expands to instances 0..n-1 of that class) or
`PATH:CLASS`, one mesh file with the user's class label (split on the last colon, so POSIX paths
work; Windows drive letters do not). The returned order is the order of the spec, which fixes
object indices downstream.
"""

from __future__ import annotations

from render.objects.meshfile import load_mesh_file
from render.objects.model import ObjectModel, ObjectSpecError
from render.objects.procedural import make_procedural, procedural_classes


def spec_items(spec: str) -> list[tuple[str, str | None]]:
    """Items of a spec as (class name, None) or (path, class label) pairs, in order.

    Raises:
        ObjectSpecError: an unknown class name, a PATH:CLASS item with an empty part, or no items.
    """
    items: list[tuple[str, str | None]] = []
    classes = procedural_classes()
    for raw in spec.split(","):
        item = raw.strip()
        if not item:
            continue
        if ":" in item:
            path, label = (part.strip() for part in item.rsplit(":", 1))
            if not path or not label:
                raise ObjectSpecError(
                    f"objects item {item!r}: PATH:CLASS needs both a path and a class label"
                )
            items.append((path, label))
        elif item.lower() in classes:
            items.append((item.lower(), None))
        else:
            raise ObjectSpecError(
                f"objects item {item!r} is not a procedural class; valid classes: {', '.join(classes)}; "
                "a mesh file is given as PATH:CLASS (e.g. /data/drill.obj:drill)"
            )
    if not items:
        raise ObjectSpecError(
            f"objects spec {spec!r} names no objects; e.g. 'can,mug,/data/drill.obj:drill'"
        )
    return items


def parse_objects(
    spec: str, instances_per_class: int, seed: int, point_spacing: float = 0.005
) -> list[ObjectModel]:
    """Build the objects a spec names: for each class item, instances 0..`instances_per_class`-1
    (with `seed`); for each PATH:CLASS item, the loaded file (units detected).

    Raises:
        ObjectSpecError: bad spec (see `spec_items`), instances_per_class < 1, duplicate object ids.
        MeshFileError: a file item that cannot be loaded (the message names the file).
    """
    if int(instances_per_class) != instances_per_class or instances_per_class < 1:
        raise ObjectSpecError(
            f"instances_per_class must be a positive integer, got {instances_per_class}"
        )
    objects: list[ObjectModel] = []
    for name, label in spec_items(spec):
        if label is None:
            objects += [
                make_procedural(name, i, seed, point_spacing)
                for i in range(int(instances_per_class))
            ]
        else:
            objects.append(load_mesh_file(name, label, point_spacing))
    seen: dict[str, str] = {}
    for obj in objects:
        if obj.object_id in seen:
            raise ObjectSpecError(
                f"duplicate object id {obj.object_id!r} (from {seen[obj.object_id]} and {obj.source}); "
                "list each class once and give mesh files distinct file names"
            )
        seen[obj.object_id] = obj.source
    return objects
