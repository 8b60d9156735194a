"""Objects on the table and their placement: instances of the catalogue's classes.

An instance is a catalogue shape (mlmd.shapes) with its own scale, height and colour,
lying flat at (x, y, yaw) in the robot base frame with its bottom at ``z`` (0 on the
table, the floor height inside a container). Colours live here, not in the catalogue.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from mlmd.shapes import Shape, shape_of

#: The region the robot reaches comfortably, in the base frame (m); footprints stay inside.
REACH_X = (0.25, 0.55)
REACH_Y = (-0.25, 0.25)
#: Containers may reach a little further: the robot only needs to reach their inside.
CONTAINER_REACH_X = (0.22, 0.58)
CONTAINER_REACH_Y = (-0.27, 0.27)
#: Thickness of a container's floor: what sits inside rests this high above the table.
CONTAINER_FLOOR = shape_of("white_container").floor  # the catalogue's, as the Drake cell uses
#: Clear gap kept between footprints when placing (m).
GAP = 0.012

DRAGGED_CLASSES = ("square", "round", "flower", "pentagon", "hexagon", "letter_g", "letter_e", "letter_a")
CONTAINER_CLASSES = ("white_container", "black_container")

# Painted wood / printed plastic colours (sRGB, 0..1); any class may take any of them,
# so colour never gives a class away.
_PALETTE = (
    (0.80, 0.12, 0.10),
    (0.12, 0.30, 0.78),
    (0.15, 0.58, 0.22),
    (0.95, 0.80, 0.12),
    (0.95, 0.45, 0.10),
    (0.50, 0.22, 0.68),
    (0.12, 0.68, 0.78),
    (0.93, 0.50, 0.62),
    (0.78, 0.58, 0.36),
    (0.60, 0.60, 0.58),
)
_CONTAINER_COLOURS = {"white_container": (0.90, 0.90, 0.88), "black_container": (0.07, 0.07, 0.08)}


@dataclass(frozen=True)
class PlacedObject:
    """One object instance in the base frame. ``height`` is its top above its bottom."""

    id: int
    class_name: str
    x: float
    y: float
    yaw: float
    scale: float
    height: float
    colour: tuple[float, float, float]
    z: float = 0.0

    @property
    def shape(self) -> Shape:
        return shape_of(self.class_name)

    @property
    def is_container(self) -> bool:
        return self.shape.container

    @property
    def top(self) -> float:
        """Height of the top face above the table (m)."""
        return self.z + self.height

    def outline(self) -> np.ndarray:
        """Footprint (N, 2) in the base frame."""
        return self.shape.placed(self.x, self.y, self.yaw, self.scale)

    def inner_outline(self) -> np.ndarray:
        """A container's floor outline in the base frame (the outline for other objects)."""
        inner = self.shape.inner_outline() * self.scale
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return inner @ np.array([[c, -s], [s, c]]).T + np.array([self.x, self.y])

    def radius(self) -> float:
        return self.shape.radius * self.scale

    def moved(self, x: float, y: float, yaw: float, z: float = 0.0) -> PlacedObject:
        return replace(self, x=float(x), y=float(y), yaw=float(yaw), z=float(z))


def new_object(rng: np.random.Generator, class_name: str, ident: int) -> PlacedObject:
    """An instance of ``class_name`` with per-instance scale, height and colour (not yet placed)."""
    shape = shape_of(class_name)
    if shape.container:
        scale = float(rng.uniform(0.95, 1.05))
        height = shape.height * float(rng.uniform(0.9, 1.1))
        base = _CONTAINER_COLOURS.get(class_name, (0.5, 0.5, 0.5))
        colour = tuple(float(np.clip(c + rng.uniform(-0.03, 0.03), 0, 1)) for c in base)
    else:
        scale = float(rng.uniform(0.92, 1.08))
        height = shape.height * float(rng.uniform(0.9, 1.1))
        base = _PALETTE[int(rng.integers(len(_PALETTE)))]
        colour = tuple(float(np.clip(c + rng.uniform(-0.05, 0.05), 0, 1)) for c in base)
    return PlacedObject(ident, class_name, 0.0, 0.0, 0.0, scale, height, colour)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- overlap


def _convex(points: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.convexHull(points.astype(np.float32)).reshape(-1, 2).astype(float)


def hulls_overlap(a: np.ndarray, b: np.ndarray, margin: float = 0.0) -> bool:
    """Whether two convex footprints (N, 2) come closer than ``margin`` (separating axes)."""
    for poly in (a, b):
        edges = np.roll(poly, -1, axis=0) - poly
        normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1)
        normals /= np.linalg.norm(normals, axis=1, keepdims=True) + 1e-12
        pa, pb = a @ normals.T, b @ normals.T
        separated = (pa.max(axis=0) + margin < pb.min(axis=0)) | (pb.max(axis=0) + margin < pa.min(axis=0))
        if np.any(separated):
            return False
    return True


def inside(points: np.ndarray, polygon: np.ndarray) -> bool:
    """Whether every point (N, 2) lies inside the convex ``polygon`` (counter-clockwise or not)."""
    import cv2

    contour = polygon.astype(np.float32).reshape(-1, 1, 2)
    return all(cv2.pointPolygonTest(contour, (float(p[0]), float(p[1])), False) >= 0 for p in points)


class Placer:
    """Rejection sampling of non-overlapping footprints inside a region of the table."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng
        self.taken: list[np.ndarray] = []

    def block(self, footprint: np.ndarray) -> None:
        """Keep a footprint (or a target spot) free."""
        self.taken.append(_convex(footprint))

    def free(self, footprint: np.ndarray, gap: float = GAP) -> bool:
        hull = _convex(footprint)
        return not any(hulls_overlap(hull, t, gap) for t in self.taken)

    def place(self, obj: PlacedObject, max_tries: int = 2000, yaw_range: float = math.pi) -> PlacedObject:
        """``obj`` moved to a random free spot in reach (containers near-axis-aligned)."""
        rx, ry = (CONTAINER_REACH_X, CONTAINER_REACH_Y) if obj.is_container else (REACH_X, REACH_Y)
        if obj.is_container:
            yaw_range = min(yaw_range, 0.2)
        for _ in range(max_tries):
            yaw = float(self.rng.uniform(-yaw_range, yaw_range))
            trial = obj.moved(self.rng.uniform(*rx), self.rng.uniform(*ry), yaw)
            outline = trial.outline()
            if outline[:, 0].min() < rx[0] or outline[:, 0].max() > rx[1]:
                continue
            if outline[:, 1].min() < ry[0] or outline[:, 1].max() > ry[1]:
                continue
            if self.free(outline):
                self.block(outline)
                return trial
        raise RuntimeError(f"no free spot for a {obj.class_name} after {max_tries} tries")

    def spot(self, obj: PlacedObject, max_tries: int = 2000) -> PlacedObject:
        """Like :meth:`place` for a target spot of ``obj`` (blocked for later objects)."""
        return self.place(obj, max_tries)


def place_inside(
    rng: np.random.Generator, obj: PlacedObject, container: PlacedObject, others: Sequence[PlacedObject] = ()
) -> PlacedObject:
    """``obj`` at a random pose fully inside ``container``'s floor, clear of ``others`` in it."""
    inner = container.inner_outline()
    margin = 0.004
    for _ in range(2000):
        dx, dy = rng.uniform(-1, 1, size=2) * 0.05 * container.scale
        trial = obj.moved(
            container.x + dx, container.y + dy, float(rng.uniform(-math.pi, math.pi)), CONTAINER_FLOOR
        )
        outline = trial.outline()
        grown = outline + margin * (outline - outline.mean(axis=0)) / (
            np.linalg.norm(outline - outline.mean(axis=0), axis=1, keepdims=True) + 1e-9
        )
        if not inside(grown, inner):
            continue
        if any(hulls_overlap(_convex(outline), _convex(o.outline()), 0.004) for o in others):
            continue
        return trial
    raise RuntimeError(f"a {obj.class_name} does not fit in the {container.class_name} {container.id}")


def is_inside(obj: PlacedObject, container: PlacedObject) -> bool:
    """The paper's success test: every vertex of ``obj``'s outline lies inside the container floor."""
    return inside(obj.outline(), container.inner_outline())
