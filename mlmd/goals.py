"""The paper's measures of a placement (section 4.4): the success predicate and EID.

Success: a dragged object is in its target when every vertex and every edge of its
placed outline lies inside the target's outline; for a container, inside the inner
outline of its floor (the walls are not a place to put things). The outlines come from
the catalogue (:mod:`mlmd.shapes`), so this module agrees with the simulation and the
synthetic camera on what each class looks like. Touching the boundary counts as inside,
within ``tol`` metres.

EID (eq. 3): the mean, over samples, of the distance in the base frame's xy plane
between a dragged object's centre and its target's centre.

Pure numpy; positions in metres, yaw in radians about base z.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np

from mlmd.model import Pose
from mlmd.shapes import shape_of

DEFAULT_TOL_M = 1e-6


def placed_outline(class_name: str, x: float, y: float, yaw: float) -> np.ndarray:
    """The class's outline (N, 2) in the base frame for an object centred at (x, y)."""
    return shape_of(class_name).placed(x, y, yaw)


def target_region(class_name: str, x: float, y: float, yaw: float) -> np.ndarray:
    """Where a part must lie to be "in" an object of this class: a container's inner
    outline, any other object's own outline."""
    shape = shape_of(class_name)
    c, s = math.cos(yaw), math.sin(yaw)
    rot = np.array([[c, -s], [s, c]])
    return shape.inner_outline() @ rot.T + np.array([x, y])


def point_in_polygon(point: Sequence[float], polygon: np.ndarray, tol: float = DEFAULT_TOL_M) -> bool:
    """Whether ``point`` is inside ``polygon`` (N, 2) or within ``tol`` of its boundary."""
    p = np.asarray(point, dtype=float)
    a, b = polygon, np.roll(polygon, -1, axis=0)
    if np.min(_segment_distances(p, a, b)) <= tol:
        return True
    # even-odd rule: count the edges a ray towards +x crosses
    crosses = (a[:, 1] > p[1]) != (b[:, 1] > p[1])
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = a[:, 0] + (p[1] - a[:, 1]) * (b[:, 0] - a[:, 0]) / (b[:, 1] - a[:, 1])
    return bool(np.count_nonzero(crosses & (x_at > p[0])) % 2)


def inside_by(point: Sequence[float], polygon: np.ndarray, margin: float) -> bool:
    """Whether ``point`` is inside ``polygon`` and at least ``margin`` from its boundary."""
    p = np.asarray(point, dtype=float)
    a, b = polygon, np.roll(polygon, -1, axis=0)
    return float(np.min(_segment_distances(p, a, b))) >= margin and point_in_polygon(p, polygon, tol=0.0)


def _segment_distances(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    length2 = np.maximum(np.sum(ab * ab, axis=1), 1e-300)
    t = np.clip(np.sum((p - a) * ab, axis=1) / length2, 0.0, 1.0)
    return np.linalg.norm(a + t[:, None] * ab - p, axis=1)


def _cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))


def _properly_cross(p1, p2, q1, q2, tol: float) -> bool:
    """Whether segments p1p2 and q1q2 cross at a point interior to both (beyond ``tol``)."""
    d1, d2 = _cross(q1, q2, p1), _cross(q1, q2, p2)
    d3, d4 = _cross(p1, p2, q1), _cross(p1, p2, q2)
    # scale the tolerance by the segments' lengths: the cross product is an area
    eps_q = tol * float(np.linalg.norm(q2 - q1))
    eps_p = tol * float(np.linalg.norm(p2 - p1))
    return ((d1 > eps_q and d2 < -eps_q) or (d1 < -eps_q and d2 > eps_q)) and (
        (d3 > eps_p and d4 < -eps_p) or (d3 < -eps_p and d4 > eps_p)
    )


def polygon_inside(inner: np.ndarray, outer: np.ndarray, tol: float = DEFAULT_TOL_M) -> bool:
    """Every vertex and every edge of ``inner`` inside ``outer`` (both (N, 2) polygons).

    Vertices inside are not enough for a non-convex ``outer``: an edge may leave it
    through a notch and come back, so edges are also tested for crossing its boundary.
    """
    inner, outer = np.asarray(inner, float), np.asarray(outer, float)
    if not all(point_in_polygon(v, outer, tol) for v in inner):
        return False
    for p1, p2 in zip(inner, np.roll(inner, -1, axis=0), strict=True):
        for q1, q2 in zip(outer, np.roll(outer, -1, axis=0), strict=True):
            if _properly_cross(p1, p2, q1, q2, tol):
                return False
        # an edge whose midpoint is outside left through a vertex of ``outer``
        if not point_in_polygon((p1 + p2) / 2, outer, tol):
            return False
    return True


def object_in_target(
    object_class: str, object_pose: Pose, target_class: str, target_pose: Pose, tol: float = DEFAULT_TOL_M
) -> bool:
    """The paper's success test for one dragged object and the base object it had to reach."""
    ox, oy, _ = object_pose.position
    tx, ty, _ = target_pose.position
    part = placed_outline(object_class, ox, oy, object_pose.yaw())
    region = target_region(target_class, tx, ty, target_pose.yaw())
    return polygon_inside(part, region, tol)


def eid(pairs: Iterable[tuple[Sequence[float], Sequence[float]]]) -> float:
    """Eq. 3: the mean xy distance between each object's centre and its target's centre.

    ``pairs`` holds (object centre, target centre), each (x, y) or (x, y, z); z is
    ignored. With several objects per trial, pass every object's pair: the mean of the
    per-object means equals this mean when each object has one sample per trial.
    """
    distances = [float(np.hypot(float(o[0]) - float(t[0]), float(o[1]) - float(t[1]))) for o, t in pairs]
    if not distances:
        raise ValueError("EID needs at least one (object, target) pair")
    return float(np.mean(distances))
