"""Where to pick and where to put down: poses, footprints, free table spots, container slots.

Conventions of the motion planner: a step's pick and place are TCP poses with the tool
pointing down, of which only the position and the yaw (rotation about base z, as a
quaternion from rpy (0, 0, yaw)) are read; the part turns by place yaw minus pick yaw.
The pick is the object's top-face centre; the place is the surface under it (table or a
container's floor) plus the object's height plus a small gap, so the part is let go just
above where it will rest.

Footprints are the catalogue's outlines (:mod:`mlmd.shapes`) scaled by what the detector
measured, grown by a margin: the detector's size and position are not exact.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from mlmd.goals import point_in_polygon
from mlmd.model import DetectedObject, Pose
from mlmd.shapes import shape_of

#: the part is let go this far above the surface it will rest on (m)
RELEASE_GAP_M = 0.002
#: footprints are grown by this much around their outline (m): detection error
FOOTPRINT_MARGIN_M = 0.002
#: parts set into a container keep this far from its walls and from each other (m): more
#: than the planner's collision padding (4 mm by default), which the carried part must clear
CONTAINER_CLEARANCE_M = 0.006
#: free table spots keep this far from every other footprint and target spot (m)
TABLE_CLEARANCE_M = 0.012
#: the table region a free spot may use: inside the camera's view and the robot's reach (m)
FREE_X = (0.25, 0.55)
FREE_Y = (-0.25, 0.25)
#: the grid free table spots are searched on (m)
GRID_M = 0.005
#: the finer grid container slots are searched on (m): parts fit there with millimetres to spare
SLOT_GRID_M = 0.002
#: grid points tested at once, in order, by a slot or free-spot search (a fit is usually among the first)
FIT_BLOCK = 64


def wrap(angle: float) -> float:
    return math.atan2(math.sin(angle), math.cos(angle))


def scale_of(obj: DetectedObject) -> float:
    """The object's size relative to its catalogue shape, from the detected footprint
    (1 when the detector gives none)."""
    if not obj.size or min(obj.size) <= 0:
        return 1.0
    import cv2

    (_, _), (w, h), _ = cv2.minAreaRect(shape_of(obj.class_name).outline.astype(np.float32))
    nominal = float(w) * float(h)
    if nominal <= 0:
        return 1.0
    return float(np.clip(math.sqrt(obj.size[0] * obj.size[1] / nominal), 0.8, 1.25))


def tcp_pose(x: float, y: float, z: float, yaw: float) -> Pose:
    return Pose.from_xyz_rpy((float(x), float(y), float(z)), (0.0, 0.0, float(yaw)))


@dataclass(frozen=True)
class Footprint:
    """An object's outline at yaw 0 (scaled, grown by the margin) and its convex hull."""

    outline: np.ndarray
    hull: np.ndarray

    @staticmethod
    def of(obj: DetectedObject, margin: float = FOOTPRINT_MARGIN_M, min_scale: float = 0.0) -> Footprint:
        """``min_scale``: never smaller than this times the catalogue outline."""
        outline = shape_of(obj.class_name).outline * max(scale_of(obj), min_scale)
        r = np.linalg.norm(outline, axis=1, keepdims=True)
        grown = outline * (1.0 + margin / np.maximum(r, 1e-9))
        return Footprint(grown, convex_hull(grown))

    def placed(self, x: float, y: float, yaw: float) -> np.ndarray:
        """The hull in the base frame at (x, y, yaw)."""
        c, s = math.cos(yaw), math.sin(yaw)
        return self.hull @ np.array([[c, -s], [s, c]]).T + np.array([x, y])


def convex_hull(points: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.convexHull(np.asarray(points, np.float32)).reshape(-1, 2).astype(float)


def hulls_overlap(a: np.ndarray, b: np.ndarray, gap: float = 0.0) -> bool:
    """Whether two convex polygons come closer than ``gap`` (separating axis test)."""
    return bool(overlaps_at(a, np.zeros((1, 2)), b, gap)[0])


def overlaps_at(a: np.ndarray, offsets: np.ndarray, b: np.ndarray, gap: float = 0.0) -> np.ndarray:
    """(T,) whether convex polygon ``a`` moved by each of ``offsets`` (T, 2) comes closer
    than ``gap`` to convex polygon ``b``: the separating axis test for every offset at once
    (a free-spot search tries hundreds; one test at a time was most of task 2's PLAN)."""
    axes = np.concatenate([_edge_normals(a), _edge_normals(b)])
    pa, pb = a @ axes.T, b @ axes.T  # (points, axes)
    shift = offsets @ axes.T  # (T, axes)
    apart = (pa.max(axis=0) + shift + gap < pb.min(axis=0)) | (pb.max(axis=0) + gap < pa.min(axis=0) + shift)
    return ~apart.any(axis=1)


def _edge_normals(poly: np.ndarray) -> np.ndarray:
    edges = np.roll(poly, -1, axis=0) - poly
    normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
    return normals / (np.linalg.norm(normals, axis=1, keepdims=True) + 1e-12)


# --------------------------------------------------------------------------- containers


def container_region(container: DetectedObject, max_scale: float = math.inf) -> np.ndarray:
    """The inner outline of a container's floor in the base frame (scaled as detected,
    at most ``max_scale`` times the catalogue's)."""
    inner = shape_of(container.class_name).inner_outline() * min(scale_of(container), max_scale)
    c, s = math.cos(container.yaw), math.sin(container.yaw)
    return inner @ np.array([[c, -s], [s, c]]).T + np.asarray(container.position[:2])


def holds(container: DetectedObject, xy: Sequence[float]) -> bool:
    """Whether the point ``xy`` lies over the container's floor."""
    return shape_of(container.class_name).container and point_in_polygon(xy, container_region(container))


def container_holding(xy: Sequence[float], objects: Iterable[DetectedObject]) -> int | None:
    """The index among ``objects`` of the container whose floor lies under ``xy``."""
    for i, o in enumerate(objects):
        if holds(o, xy):
            return i
    return None


def _yaw_options(current: float, reference: float, count: int = 24) -> list[float]:
    """Candidate yaws, the smallest turn from ``current`` first (the part's own yaw, then
    ``count`` steps aligned with ``reference``, the container's yaw)."""
    options = [current] + [wrap(reference + k * 2 * math.pi / count) for k in range(count)]
    return sorted(options, key=lambda a: abs(wrap(a - current)))


def container_slots(
    container: DetectedObject,
    parts: Sequence[DetectedObject],
    obstacles: Sequence[np.ndarray] = (),
    tool_clearance: float = 0.0,
    stack: bool = False,
) -> list[tuple[float, float, float]] | None:
    """A pose (x, y, yaw) for each of ``parts`` inside ``container``, every footprint within
    the floor and clear of the others and of ``obstacles`` (hulls already in it), and every
    centre (where the tool comes down) ``tool_clearance`` from the walls. Each part takes
    the smallest turn that fits.

    One part goes to the centre; several are spread out, each as far from those placed
    before as it fits, the first in a corner. With ``stack``, the first goes where one part
    would and the others onto it, at the same point. None when they do not all fit.
    """
    # The planner models parts and containers at their catalogue size: a slot must suit
    # both that model and the detected sizes, so the larger part and smaller container win.
    region = container_region(container, max_scale=1.0)
    c, s = math.cos(container.yaw), math.sin(container.yaw)
    to_local = np.array([[c, s], [-s, c]])  # base -> container frame
    centre = np.asarray(container.position[:2], float)
    inner_half = np.abs((region - centre) @ to_local.T).max(axis=0)
    half = inner_half - CONTAINER_CLEARANCE_M
    reach = inner_half - tool_clearance
    if np.any(reach < 0):
        return None
    steps = [
        np.arange(-np.floor(r / SLOT_GRID_M), np.floor(r / SLOT_GRID_M) + 1) * SLOT_GRID_M for r in reach
    ]
    grid = grid_points(steps[0], steps[1])
    world = grid @ to_local + centre  # container frame -> base
    placed: list[np.ndarray] = list(obstacles)
    centres: list[np.ndarray] = [h.mean(axis=0) for h in obstacles]
    out: list[tuple[float, float, float]] = []
    for part in parts:
        foot = Footprint.of(part, 0.0, min_scale=1.0)
        hulls = [(yaw, foot.placed(0.0, 0.0, yaw)) for yaw in _yaw_options(part.yaw, container.yaw)]
        if stack and out:  # onto the stack's first part: the one point it took
            order = np.flatnonzero(np.all(world == out[0][:2], axis=1))
        elif centres:
            d = np.min(np.linalg.norm(world[:, None, :] - np.array(centres)[None], axis=2), axis=1)
            order = np.argsort(-d, kind="stable")
        elif len(parts) == 1 or stack:
            order = np.argsort(np.linalg.norm(grid, axis=1), kind="stable")
        else:
            order = np.argsort(-(grid[:, 0] + grid[:, 1]), kind="stable")
        slot = _first_fit(order, world, hulls, centre, to_local, half, placed)
        if slot is None:
            return None
        x, y, yaw, hull = slot
        if not stack:  # a stack's parts lie on each other, not beside
            placed.append(hull)
            centres.append(np.array([x, y]))
        out.append((x, y, yaw))
    return out


def _first_fit(order, world, hulls, centre, to_local, half, placed):
    """The first grid point (in ``order``) and yaw where the hull fits; None if nowhere.

    Grid points are tried a block at a time, in order: a slot is usually among the first
    few, and testing every point at every yaw was most of task 6's PLAN."""
    for start in range(0, len(order), FIT_BLOCK):
        block = order[start : start + FIT_BLOCK]
        fits = np.array([_fits(hull0, world[block], centre, to_local, half, placed) for _, hull0 in hulls])
        hit = np.flatnonzero(fits.any(axis=0))
        if hit.size:
            k, j = block[hit[0]], int(np.argmax(fits[:, hit[0]]))
            x, y = world[k]
            return float(x), float(y), float(hulls[j][0]), hulls[j][1] + np.array([x, y])
    return None


def _fits(hull0, points, centre, to_local, half, placed) -> np.ndarray:
    """(T,) whether ``hull0`` moved to each of ``points`` lies within ``half`` of the
    container's centre (in its frame) and clear of every hull in ``placed``."""
    local = (hull0[None] + points[:, None, :] - centre) @ to_local.T  # (T, corners, 2)
    ok = ~np.any(np.abs(local) > half, axis=(1, 2))
    for other in placed:
        ok &= ~overlaps_at(hull0, points, other, CONTAINER_CLEARANCE_M)
    return ok


# --------------------------------------------------------------------------- the table


def free_spot(
    part: DetectedObject,
    near: Sequence[float],
    yaw: float,
    blocked: Sequence[np.ndarray],
    region: tuple[tuple[float, float], tuple[float, float]] = (FREE_X, FREE_Y),
) -> tuple[float, float] | None:
    """The free table spot for ``part`` (at ``yaw``) nearest to ``near``: its footprint
    inside ``region`` and ``TABLE_CLEARANCE_M`` clear of every hull in ``blocked``.

    Grid points are tried nearest first, a block at a time, like a container's slots:
    the spot is usually among the first few of the table's 6000."""
    foot = Footprint.of(part)
    (x0, x1), (y0, y1) = region
    grid = grid_points(np.arange(x0, x1 + 1e-9, GRID_M), np.arange(y0, y1 + 1e-9, GRID_M))
    order = np.argsort(np.linalg.norm(grid - np.asarray(near[:2]), axis=1), kind="stable")
    hull = foot.placed(0.0, 0.0, yaw)
    low, high = hull.min(axis=0), hull.max(axis=0)
    for start in range(0, len(order), FIT_BLOCK):
        points = grid[order[start : start + FIT_BLOCK]]
        lo, hi = points + low, points + high
        fits = (lo[:, 0] >= x0) & (hi[:, 0] <= x1) & (lo[:, 1] >= y0) & (hi[:, 1] <= y1)
        for b in blocked:
            fits &= ~overlaps_at(hull, points, b, TABLE_CLEARANCE_M)
        hit = np.flatnonzero(fits)
        if hit.size:
            return float(points[hit[0], 0]), float(points[hit[0], 1])
    return None


def grid_points(us: np.ndarray, vs: np.ndarray) -> np.ndarray:
    """(len(us) * len(vs), 2) every (u, v), u-major: ``[(u, v) for u in us for v in vs]``."""
    return np.stack(np.meshgrid(us, vs, indexing="ij"), axis=-1).reshape(-1, 2)
