"""The simulated cell in Drake: the IRB120 with its tool, the table, and the detected objects.

Objects are rebuilt in the robot base frame from the catalogue (:mod:`mlmd.shapes`):

* a dragged object is its outline extruded from what it stands on (a container's floor
  under its centre, or the table) up to its top face, ``DetectedObject.position`` being
  the top face's centre (:func:`mlmd.standing.standing_heights`); collision uses the outline's convex
  hull, or where that has many vertices a polygon of at most ``COLLISION_HULL_VERTICES``
  around it (:func:`covering_outline`);
* a container (base object; the detector reports height 0 for these) is an open tray:
  a floor ``CONTAINER_FLOOR_M`` thick and four walls of the catalogue height, ``wall``
  thick, around its footprint's bounding rectangle.

The robot and the table are fixed per cell and go into the plant once; objects change
per job and are handed to the collision checker as added shapes (:func:`object_parts`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import cv2
import numpy as np
from mlmd_plugins.drake.robot import RobotHandles, add_irb120
from pydrake.geometry import Box, Convex, Shape
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import CoulombFriction, MultibodyPlant
from pydrake.multibody.tree import SpatialInertia
from pydrake.planning import RobotDiagram, RobotDiagramBuilder

from mlmd.config import CellConfig
from mlmd.model import DetectedObject
from mlmd.shapes import Shape as CatalogueShape
from mlmd.shapes import shape_of

#: the floor of a container tray; parts placed in a container rest on top of it.
CONTAINER_FLOOR_M = shape_of("white_container").floor  # the catalogue's floor thickness
TABLE_THICKNESS_M = 0.05
#: A convex shape added to the collision checker costs about 0.7 ms plus 0.06 ms a
#: vertex here (a round part's 48-gon hull 3.4 ms, a 12-gon 1.3), and a plan adds each
#: object again wherever it is put down. Cut to this many vertices, the covering polygon
#: (:func:`covering_outline`) lies at most 0.9 mm outside a round part's hull, 0.4 mm
#: outside a flower's; the checker pads the environment by 4 mm besides.
COLLISION_HULL_VERTICES = 12


@dataclass(frozen=True)
class Part:
    """One collision shape of a scene object, posed in the base frame."""

    name: str
    shape: Shape
    pose: RigidTransform


#: the body, welded to the flange, that what the tool holds is added to in the planner's
#: collision checker, so that the held part can be treated apart from the arm
PAYLOAD_BODY = "payload"


def build_robot_diagram(cell: CellConfig) -> tuple[RobotDiagram, RobotHandles]:
    """The arm, its tool and the table in one plant (robot base = world frame), with a
    massless ``PAYLOAD_BODY`` welded to the flange."""
    builder = RobotDiagramBuilder(time_step=0.0)
    plant = builder.plant()
    handles = add_irb120(plant, builder.parser(), cell.robot.tool)
    payload = plant.AddRigidBody(PAYLOAD_BODY, handles.instance, SpatialInertia.Zero())
    plant.WeldFrames(handles.flange.body_frame(), payload.body_frame())
    add_table(plant, cell)
    plant.Finalize()
    return builder.Build(), handles


def add_table(plant: MultibodyPlant, cell: CellConfig) -> None:
    """The table top as a box welded to the world, its top face at ``table.height``."""
    t = cell.table
    X = RigidTransform([t.centre[0], t.centre[1], t.height - TABLE_THICKNESS_M / 2])
    box = Box(t.size[0], t.size[1], TABLE_THICKNESS_M)
    world = plant.world_body()
    plant.RegisterCollisionGeometry(world, X, box, "table_collision", CoulombFriction(0.6, 0.5))
    plant.RegisterVisualGeometry(world, X, box, "table_visual", np.array([0.75, 0.7, 0.6, 1.0]))


def object_parts(
    obj: DetectedObject, name: str, height: float, position=None, yaw: float | None = None
) -> list[Part]:
    """The collision shapes of ``obj`` in the base frame, ``height`` tall (see
    :func:`mlmd.standing.standing_heights`), at its detected pose or at (``position``, ``yaw``) when
    given (``position`` = top-face centre, as detected)."""
    shape = shape_of(obj.class_name)
    x, y, z_top = obj.position if position is None else position
    yaw = obj.yaw if yaw is None else yaw
    bottom = z_top - (obj.height if shape.container else height)
    R = RotationMatrix.MakeZRotation(yaw)
    if shape.container:
        return [
            Part(f"{name}_{i}", s, RigidTransform(R, [x, y, bottom]) @ X)
            for i, (s, X) in enumerate(container_pieces(shape))
        ]
    solid = collision_solid(shape, 0.0, height, name)
    return [Part(name, solid, RigidTransform(R, [x, y, bottom]))]


def collision_solid(shape: CatalogueShape, z0: float, z1: float, label: str) -> Convex:
    """What the planner checks a part as: :func:`extruded` of its :func:`covering_outline`."""
    outline = covering_outline(shape.outline)
    return extruded(dataclasses.replace(shape, outline=outline), z0, z1, label)


def covering_outline(outline: np.ndarray, most: int = COLLISION_HULL_VERTICES) -> np.ndarray:
    """The convex hull of ``outline`` (N, 2), with at most ``most`` vertices: while it has
    more, the edge whose removal grows it least is dropped, its neighbours extended to
    meet. The result contains the hull, so a collision check against it is conservative."""
    key = (outline.tobytes(), outline.shape, most)
    if key not in _covers:
        hull = cv2.convexHull(outline.astype(np.float32), clockwise=False).reshape(-1, 2)
        _covers[key] = _drop_edges(hull.astype(float), most)
    return _covers[key].copy()


_covers: dict[tuple, np.ndarray] = {}


def _drop_edges(poly: np.ndarray, most: int) -> np.ndarray:
    """A convex polygon (counter-clockwise) cut down to ``most`` vertices by edge removal."""
    poly = [np.asarray(v) for v in poly]
    while len(poly) > most:
        best = None
        n = len(poly)
        for i in range(n):  # edge i runs from poly[i] to poly[i + 1]
            a, b, c, d = poly[i - 1], poly[i], poly[(i + 1) % n], poly[(i + 2) % n]
            meet = _meet(a, b, c, d)  # where the edges before and after edge i meet
            if meet is None:
                continue
            edge = c - b
            growth = abs(_cross(edge, meet - b)) / float(np.linalg.norm(edge))
            if best is None or growth < best[0]:
                best = (growth, i, meet)
        if best is None:
            break
        _, i, meet = best
        poly[i] = meet
        del poly[(i + 1) % n]
    return np.array(poly)


def _meet(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray) -> np.ndarray | None:
    """Where line a->b, continued past b, meets line d->c, continued past c; None when
    they do not meet on that side (the polygon would open)."""
    r, s = b - a, c - d
    denom = _cross(r, s)
    if abs(denom) < 1e-15:
        return None
    t = _cross(d - a, s) / denom
    u = _cross(d - a, r) / denom
    if t < 1.0 or u < 1.0:
        return None
    return a + t * r


def _cross(p: np.ndarray, q: np.ndarray) -> float:
    return float(p[0] * q[1] - p[1] * q[0])


def extruded(shape: CatalogueShape, z0: float, z1: float, label: str) -> Convex:
    """The outline's convex hull extruded between heights ``z0`` and ``z1`` (z0 < z1)."""
    outline = shape.outline
    n = len(outline)
    points = np.zeros((3, 2 * n))
    points[:2, :n] = outline.T
    points[:2, n:] = outline.T
    points[2, :n] = z0
    points[2, n:] = z1
    return Convex(points, label)


def container_pieces(shape: CatalogueShape) -> list[tuple[Shape, RigidTransform]]:
    """A tray's floor and four walls, in the container's frame (origin at its bottom centre)."""
    lo, hi = shape.outline.min(axis=0), shape.outline.max(axis=0)
    cx, cy = (lo + hi) / 2
    lx, ly = hi - lo
    w, h, f = shape.wall, shape.height, CONTAINER_FLOOR_M
    pieces: list[tuple[Shape, RigidTransform]] = [
        (Box(lx - 2 * w, ly - 2 * w, f), RigidTransform([cx, cy, f / 2])),
    ]
    for sign in (-1.0, 1.0):
        pieces.append((Box(lx, w, h), RigidTransform([cx, cy + sign * (ly - w) / 2, h / 2])))
        pieces.append((Box(w, ly - 2 * w, h), RigidTransform([cx + sign * (lx - w) / 2, cy, h / 2])))
    return pieces
