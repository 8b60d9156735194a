"""The object catalogue: each class's footprint outline and nominal height.

The synthetic cell draws objects from it, the Drake cell rebuilds detected objects from
it, and the success predicate tests outlines from it, so all three agree on what a
"pentagon" is. Outlines are counter-clockwise polygons in metres, centred on the
object's centre, at yaw 0. A cell with other objects adds entries with
:func:`register_shape` (from a plugin) and lists the class in its config.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Shape:
    """One class of object: its outline (N, 2) in metres and its nominal height.

    ``container`` shapes are open trays: ``wall`` is their wall thickness, ``height`` the
    wall height and ``floor`` the floor's thickness (what sits inside rests that high
    above the table); anything whose outline lies inside the inner outline is in it.
    """

    name: str
    outline: np.ndarray
    height: float
    container: bool = False
    wall: float = 0.0
    floor: float = 0.0

    @property
    def radius(self) -> float:
        """The largest distance from the centre to the outline."""
        return float(np.max(np.linalg.norm(self.outline, axis=1)))

    def extent(self) -> tuple[float, float]:
        """The footprint's size along x and y at yaw 0."""
        span = self.outline.max(axis=0) - self.outline.min(axis=0)
        return float(span[0]), float(span[1])

    def placed(self, x: float, y: float, yaw: float, scale: float = 1.0) -> np.ndarray:
        """The outline in the base frame for an object centred at (x, y) with ``yaw``."""
        c, s = math.cos(yaw), math.sin(yaw)
        rot = np.array([[c, -s], [s, c]])
        return (self.outline * scale) @ rot.T + np.array([x, y])

    def inner_outline(self) -> np.ndarray:
        """For a container, the outline of its floor inside the walls."""
        if not self.container:
            return self.outline
        half = np.abs(self.outline).max(axis=0) - self.wall
        return _rectangle(2 * half[0], 2 * half[1])


def _regular(n: int, radius: float, phase: float = math.pi / 2) -> np.ndarray:
    a = phase + np.arange(n) * 2 * math.pi / n
    return np.stack([radius * np.cos(a), radius * np.sin(a)], axis=1)


def _rectangle(w: float, h: float) -> np.ndarray:
    return np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]])


def _flower(petals: int, r_outer: float, r_inner: float, samples: int = 80) -> np.ndarray:
    a = np.linspace(0, 2 * math.pi, samples, endpoint=False)
    r = r_inner + (r_outer - r_inner) * np.abs(np.cos(petals * a / 2))
    return np.stack([r * np.cos(a), r * np.sin(a)], axis=1)


def _block_letter(strokes: list[tuple[float, float, float, float]], size: float) -> np.ndarray:
    """A letter's outline as the convex hull of its strokes (rectangles in a unit box).

    The hull is what matters to containment and collision; the renderer draws the strokes.
    """
    pts = []
    for x0, y0, x1, y1 in strokes:
        pts += [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    arr = (np.array(pts) - 0.5) * size
    return _convex_hull(arr)


def _convex_hull(points: np.ndarray) -> np.ndarray:
    pts = sorted(map(tuple, np.unique(points, axis=0)))

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower: list = []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    upper: list = []
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return np.array(lower[:-1] + upper[:-1], dtype=float)


#: Strokes of the block letters in a unit box (x right, y up), for renderers too.
LETTER_STROKES: Mapping[str, list[tuple[float, float, float, float]]] = {
    "letter_g": [
        (0.0, 0.0, 0.25, 1.0),
        (0.0, 0.75, 1.0, 1.0),
        (0.0, 0.0, 1.0, 0.25),
        (0.75, 0.0, 1.0, 0.55),
        (0.45, 0.35, 1.0, 0.55),
    ],
    "letter_e": [(0.0, 0.0, 0.25, 1.0), (0.0, 0.75, 1.0, 1.0), (0.0, 0.0, 1.0, 0.25), (0.0, 0.4, 0.8, 0.6)],
    "letter_a": [(0.0, 0.0, 0.25, 1.0), (0.75, 0.0, 1.0, 1.0), (0.0, 0.75, 1.0, 1.0), (0.0, 0.4, 1.0, 0.6)],
}

_CATALOGUE: dict[str, Shape] = {
    "square": Shape("square", _rectangle(0.032, 0.032), 0.025),
    "round": Shape("round", _regular(48, 0.017), 0.025),
    "flower": Shape("flower", _flower(5, 0.019, 0.011), 0.020),
    "pentagon": Shape("pentagon", _regular(5, 0.019), 0.025),
    "hexagon": Shape("hexagon", _regular(6, 0.018, 0.0), 0.025),
    "letter_g": Shape("letter_g", _block_letter(LETTER_STROKES["letter_g"], 0.034), 0.015),
    "letter_e": Shape("letter_e", _block_letter(LETTER_STROKES["letter_e"], 0.034), 0.015),
    "letter_a": Shape("letter_a", _block_letter(LETTER_STROKES["letter_a"], 0.034), 0.015),
    "white_container": Shape(
        "white_container", _rectangle(0.11, 0.11), 0.03, container=True, wall=0.006, floor=0.003
    ),
    "black_container": Shape(
        "black_container", _rectangle(0.11, 0.11), 0.03, container=True, wall=0.006, floor=0.003
    ),
}


def shape_of(class_name: str) -> Shape:
    """The catalogue entry of a class; ``KeyError`` names the classes known."""
    try:
        return _CATALOGUE[class_name]
    except KeyError:
        raise KeyError(f"no shape for class {class_name!r}; known: {', '.join(sorted(_CATALOGUE))}") from None


def register_shape(shape: Shape) -> None:
    """Add a class of object to the catalogue (from a plugin that brings new objects)."""
    _CATALOGUE[shape.name] = shape


def known_shapes() -> tuple[str, ...]:
    return tuple(_CATALOGUE)
