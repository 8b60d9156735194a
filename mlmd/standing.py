"""What each detected object stands on, and so how tall it is.

Eq. (2) measures an object's height from the table (H_o = H_c - D(x, y)). An object lying
in a container stands on the container's floor, so its measured height counts the
floor's thickness as well. Every stage that rebuilds objects as solids (the planner's
collision world, the simulation) or puts one down again needs the object's own height:
from its top face down to the surface under it. Rebuilt with the measured height, a part
in a container reaches through the floor, a deep interpenetration that a contact solver
answers by flinging the part away.
"""

from __future__ import annotations

from collections.abc import Sequence

from mlmd.goals import point_in_polygon, target_region
from mlmd.model import DetectedObject, DetectedScene
from mlmd.shapes import shape_of


def floor_z(container: DetectedObject) -> float:
    """The z of a container's floor, what parts in it rest on (containers are reported at
    their base, height 0)."""
    return container.position[2] - container.height + shape_of(container.class_name).floor


def surface_under(x: float, y: float, objects: Sequence[DetectedObject], table_z: float) -> float:
    """The z of what a part at (x, y) rests on: the floor of a container under it, or the table."""
    for o in objects:
        if not shape_of(o.class_name).container:
            continue
        if point_in_polygon((x, y), target_region(o.class_name, o.position[0], o.position[1], o.yaw)):
            return floor_z(o)
    return table_z


def support_under(x: float, y: float, objects: Sequence[DetectedObject], table_z: float) -> float:
    """The z a part let go over (x, y) comes to rest on: the highest of the top faces of the
    dragged objects whose outlines cover the point (a stack), the floor of a container
    under it, and the table. ``objects`` should not hold the part itself."""
    z = surface_under(x, y, objects, table_z)
    for o in objects:
        shape = shape_of(o.class_name)
        if shape.container:
            continue
        if point_in_polygon((x, y), shape.placed(o.position[0], o.position[1], o.yaw)):
            z = max(z, o.position[2])
    return z


def standing_heights(scene: DetectedScene, table_z: float) -> tuple[float, ...]:
    """Each object's own height, by index: a dragged object's from its top face down to
    what it stands on; a container's, the catalogue's. Where the two disagree by more than
    half the measured height (a misread top), the measured height stands."""
    heights = []
    for o in scene.objects:
        shape = shape_of(o.class_name)
        if shape.container:
            heights.append(shape.height)
            continue
        measured = o.height if o.height > 0 else shape.height
        own = o.position[2] - surface_under(o.position[0], o.position[1], scene.objects, table_z)
        heights.append(own if 0.5 * measured <= own <= measured else measured)
    return tuple(heights)
