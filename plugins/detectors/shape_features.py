"""Training-free shape classification of top faces against the object catalogue.

Every class of the cell's class table gets a template from :mod:`mlmd.shapes`: its top
face (the outline; a container's rim, the outline less its floor; a block letter's
strokes) rasterised at several yaws and scales. A measured top face is described by
rotation-invariant features and given the class whose templates it is nearest to, in
units of each feature's spread:

* ``size``: the square root of the convex hull's area (m),
* ``solidity``: area over hull area (the flower's petals, the letters' gaps),
* ``hole_fraction`` and ``holes``: enclosed empty area (a container's floor, the A),
* ``bay_depth`` and ``bay_mouth``: the deepest concavity's depth and the width of its
  opening on the hull, over the size (E's and A's bays open wide, G's narrowly; the
  mouth counts only for bays deeper than a fifth of the size, as a convex face's
  shallowest notch has no meaningful mouth),
* ``spectrum``: Fourier magnitudes 2..8 of the hull's radius around its centre, over
  the mean radius (a square rings at 4, a pentagon at 5, a hexagon at 6, a disc nowhere).

Classes whose shapes are the same (the white and the black container) are told apart by
``appearance``: a class may be ``light`` or ``dark``, compared with the table's grey.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from mlmd.shapes import LETTER_STROKES, Shape, shape_of

FEATURES = (
    "size",
    "solidity",
    "hole_fraction",
    "holes",
    "bay_depth",
    "bay_mouth",
    *(f"k{k}" for k in range(2, 9)),
)
# Smallest spread of each feature, so a template that varies little is not over-trusted.
_FLOORS = np.array([0.0, 0.03, 0.03, 0.4, 0.05, 0.06, *([0.01] * 7)])
_MIN_HOLE = 0.05  # of the filled area: smaller enclosed gaps are a narrow pocket pinched shut
_DEEP_BAY = 0.2  # of the size
_SMOOTH = 0.0012  # m: notches narrower than this are depth holes at the edge, closed first
_DESPUR = 0.0015
_SIZE_FLOOR = 0.06  # of the template's size: instances vary in scale by about 8 %
_APPEARANCE_PENALTY = 100.0


def describe(mask: np.ndarray, res: float) -> np.ndarray | None:
    """The feature vector (see :data:`FEATURES`) of a binary top-face mask of ``res`` m/cell."""
    k = max(round(_SMOOTH / res), 1)
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    j = max(round(_DESPUR / res), 1)
    if j > 1:
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (j, j)))
    contours, hierarchy = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return None
    hierarchy = hierarchy.reshape(-1, 4)
    outer_ids = [i for i in range(len(contours)) if hierarchy[i, 3] < 0]
    outer_id = max(outer_ids, key=lambda i: cv2.contourArea(contours[i]))
    outer = contours[outer_id]
    filled = cv2.contourArea(outer)
    if filled < 20:
        return None
    holes = [
        cv2.contourArea(c)
        for i, c in enumerate(contours)
        if hierarchy[i, 3] == outer_id and cv2.contourArea(c) > _MIN_HOLE * filled
    ]
    area = filled - sum(holes)
    hull_pts = cv2.convexHull(outer)
    hull_area = max(cv2.contourArea(hull_pts), 1.0)
    size_px = math.sqrt(hull_area)
    depth, mouth = deepest_bay(outer, size_px)
    spectrum = radial_spectrum(hull_pts.reshape(-1, 2).astype(float))
    return np.array(
        [
            size_px * res,
            area / hull_area,
            sum(holes) / filled,
            len(holes),
            depth,
            mouth,
            *spectrum,
        ],
        dtype=float,
    )


def deepest_bay(outer: np.ndarray, size_px: float) -> tuple[float, float]:
    """Depth and mouth width, over ``size_px``, of the deepest convexity defect of a contour."""
    hull_idx = cv2.convexHull(outer, returnPoints=False)
    if len(outer) < 4 or len(hull_idx) < 4:
        return 0.0, 0.0
    try:
        defects = cv2.convexityDefects(outer, np.sort(hull_idx, axis=0))
    except cv2.error:
        return 0.0, 0.0
    if defects is None or len(defects) == 0:
        return 0.0, 0.0
    defects = defects.reshape(-1, 4)
    start, end, _, depth = defects[int(np.argmax(defects[:, 3]))]
    depth_rel = depth / 256.0 / size_px
    if depth_rel < _DEEP_BAY:
        return float(depth_rel), 0.0
    # the mouth is where the contour leaves the hull's edge and where it comes back
    pts = outer.reshape(-1, 2).astype(float)
    n = len(pts)
    seg = pts[(start + np.arange((end - start) % n + 1)) % n]
    a, b = seg[0], seg[-1]
    direction = (b - a) / max(float(np.hypot(*(b - a))), 1e-9)
    off = np.abs((seg[:, 0] - a[0]) * direction[1] - (seg[:, 1] - a[1]) * direction[0])
    tolerance = 0.08 * size_px
    far = int(np.argmax(off))
    lo, hi = far, far
    while lo > 0 and off[lo - 1] > tolerance:
        lo -= 1
    while hi < len(seg) - 1 and off[hi + 1] > tolerance:
        hi += 1
    return float(depth_rel), float(
        np.hypot(*(seg[max(lo - 1, 0)] - seg[min(hi + 1, len(seg) - 1)])) / size_px
    )


def radial_spectrum(hull: np.ndarray, samples: int = 256) -> np.ndarray:
    """Magnitudes of harmonics 2..8 of a convex outline's radius about its centroid."""
    closed = np.vstack([hull, hull[:1]])
    seg = np.diff(closed, axis=0)
    lengths = np.hypot(seg[:, 0], seg[:, 1])
    cum = np.concatenate([[0.0], np.cumsum(lengths)])
    t = np.linspace(0.0, cum[-1], 4 * samples, endpoint=False)
    pts = np.stack([np.interp(t, cum, closed[:, 0]), np.interp(t, cum, closed[:, 1])], axis=1)
    centre = pts.mean(axis=0)
    d = pts - centre
    angle = np.arctan2(d[:, 1], d[:, 0])
    radius = np.hypot(d[:, 0], d[:, 1])
    order = np.argsort(angle)
    grid = np.linspace(-math.pi, math.pi, samples, endpoint=False)
    r = np.interp(grid, angle[order], radius[order], period=2 * math.pi)
    f = np.abs(np.fft.rfft(r)) / samples
    return f[2:9] / max(f[0], 1e-9)


def template_polygons(
    shape: Shape, filled_containers: bool = False
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """A class's top face at yaw 0, scale 1: (filled polygons, holes), metres.

    With ``filled_containers`` a container is its whole outline: seen in colour alone its
    floor and rim are one surface (its floor's height is what depth tells apart)."""
    if shape.name in LETTER_STROKES:
        size = shape.extent()[0]
        polys = [
            (np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]]) - 0.5) * size
            for x0, y0, x1, y1 in LETTER_STROKES[shape.name]
        ]
        return polys, []
    if shape.container:
        return [shape.outline], ([] if filled_containers else [shape.inner_outline()])
    return [shape.outline], []


def rasterise(polys: Sequence[np.ndarray], holes: Sequence[np.ndarray], res: float) -> np.ndarray:
    """Polygons (metres) into a binary mask of ``res`` m/cell, with a margin."""
    allp = np.vstack(polys)
    origin = allp.min(axis=0) - 4 * res
    size = np.ceil((allp.max(axis=0) - origin) / res).astype(int) + 5
    mask = np.zeros((int(size[1]), int(size[0])), np.uint8)
    shift = 4

    def fill(ps: Sequence[np.ndarray], value: int) -> None:
        for p in ps:
            pts = np.round((p - origin) / res * (1 << shift)).astype(np.int32).reshape(-1, 1, 2)
            cv2.fillPoly(mask, [pts], value, lineType=cv2.LINE_8, shift=shift)

    fill(polys, 255)
    fill(holes, 0)
    return mask


@dataclass(frozen=True)
class Template:
    """The mean and spread of one class's features over yaws and scales."""

    class_name: str
    mean: np.ndarray
    spread: np.ndarray


def build_templates(
    class_names: Sequence[str], res: float, filled_containers: bool = False, pixel: float | None = None
) -> list[Template]:
    """Templates of the given classes from the catalogue (``KeyError`` for an unknown one);
    ``filled_containers`` as in :func:`template_polygons`.

    With ``pixel`` (m: what one image pixel spans on the faces) every template face is
    taken as the camera samples it (:func:`sampled`), so that its features carry the same
    ragged edge as a measured face's: a measured pentagon is some 5 % less solid than the
    polygon, which is half the way to a flower.
    """
    rng = np.random.default_rng(0)  # the same templates on every run
    out = []
    for name in class_names:
        shape = shape_of(name)
        polys, holes = template_polygons(shape, filled_containers)
        feats = []
        for scale in (0.93, 1.0, 1.07):
            for yaw in np.linspace(0.0, math.pi / 2, 7):
                c, s = math.cos(yaw), math.sin(yaw)
                rot = np.array([[c, -s], [s, c]]) * scale
                turned, turned_holes = [p @ rot.T for p in polys], [h @ rot.T for h in holes]
                if pixel is None:
                    mask = rasterise(turned, turned_holes, res)
                else:
                    mask = sampled(turned, turned_holes, res, pixel, rng)
                f = describe(mask, res)
                if f is not None:
                    feats.append(f)
        arr = np.array(feats)
        mean = arr.mean(axis=0)
        floors = _FLOORS.copy()
        floors[0] = _SIZE_FLOOR * mean[0]
        spread = np.sqrt(arr.std(axis=0) ** 2 + floors**2)
        out.append(Template(name, mean, spread))
    return out


_EDGE_LOSS = 0.3  # of a face's edge pixels that depth loses and nothing fills


def sampled(
    polys: Sequence[np.ndarray],
    holes: Sequence[np.ndarray],
    res: float,
    pixel: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """A face as the camera sees it, on a grid of ``res``: rasterised on a lattice of
    ``pixel`` at a random sub-pixel offset, some of its edge pixels lost (stereo depth
    drops them and the hole filling restores only part), closed like a measured face,
    and brought to ``res`` by the same bilinear warp."""
    shift = rng.uniform(0.0, pixel, 2)
    coarse = rasterise([p + shift for p in polys], [h + shift for h in holes], pixel)
    edge = cv2.morphologyEx(coarse, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
    coarse[edge & (coarse > 0) & (rng.random(coarse.shape) < _EDGE_LOSS)] = 0
    coarse = cv2.morphologyEx(coarse, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    up = cv2.resize(coarse, None, fx=pixel / res, fy=pixel / res, interpolation=cv2.INTER_LINEAR)
    return (up > 127).astype(np.uint8) * 255


@dataclass(frozen=True)
class ShapeMatch:
    """The best class, its score in (0, 1] and the distance of every class."""

    class_name: str
    score: float
    distances: Mapping[str, float]


def classify(
    features: np.ndarray,
    brightness: float,
    templates: Sequence[Template],
    appearance: Mapping[str, str],
    light_threshold: float,
) -> ShapeMatch:
    """The nearest template, appearance (``light``/``dark`` against ``light_threshold``,
    the top face's grey over the table's) ruling out what the colour contradicts."""
    distances = {}
    for t in templates:
        d = float(np.sum(((features - t.mean) / t.spread) ** 2))
        want = appearance.get(t.class_name, "any")
        if (want == "light" and brightness < light_threshold) or (
            want == "dark" and brightness >= light_threshold
        ):
            d += _APPEARANCE_PENALTY
        distances[t.class_name] = d
    ranked = sorted(distances, key=distances.__getitem__)
    best = ranked[0]
    # a likelihood ratio against the runner-up, so a clear match scores near 1
    weights = np.exp(-0.5 * (np.array([distances[n] for n in ranked]) - distances[best]))
    return ShapeMatch(best, float(1.0 / weights.sum()), distances)
