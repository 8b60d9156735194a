"""Segmenting objects from colour alone, for captures without depth (demo key frames).

The table is modelled first: its colour direction (the median colour of the frame, which
is mostly table) and its brightness along that direction at every pixel (a quadratic
surface in log brightness, fitted robustly to block medians, so vignetting, light
gradients and texture do not move it). Every pixel is then described relative to the
table under it:

* ``ratio``: its brightness along the table's colour over the table's (a shadow lowers
  it, a white object raises it),
* ``chroma``: the part of its colour off the table's colour direction, over the table's
  brightness (shadows and shading do not change it; a coloured object does).

Objects are what differs from the table: ``foreground = chroma > chroma_min or ratio >
light_ratio or ratio < dark_ratio``. Containers are the large foreground components;
each keeps the pixels of its own colour (a container's rim, walls and floor share one),
filled, so the objects inside it stay apart from it. Inside a light container, what is
off its floor's own colour is an object (the floor is lit, its colour well measured). A
dark piece too large for one container is cut from its shadow by brightness. Dragged
objects are what is left of the bright or coloured pixels (never the merely dark:
shadows are dark). Components that touch the image border (the demonstrator's arm comes
in from there) or are larger than any catalogue object are not objects.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .geometry import components, outline_points


@dataclass(frozen=True)
class ColourSettings:
    """Thresholds of the colour segmentation (ratios and chroma are relative to the table)."""

    chroma_min: float = 0.28  # off-table colour over the table's brightness: an object
    light_ratio: float = 1.3  # brighter than this times the table: an object
    # darker than this times the table: a dark object or a shadow (a black container on a
    # dark grey breadboard is only 0.6 of it; at 0.55, 4 of 1200 demo frames lost one)
    dark_ratio: float = 0.65
    own_chroma: float = 0.3  # a container's own pixels: this close to its colour...
    own_ratio: tuple[float, float] = (0.35, 1.3)  # ...and this bright relative to it
    blur_sigma: float = 1.0  # pixels: noise suppression before any threshold
    container_sigma: float = 2.5  # pixels: the coarser view containers are found on
    floor_dark: float = 0.86  # in a light container: darker than this times its floor, an object
    floor_chroma: float = 0.1  # ...or further off its floor's own colour than this, an object


@dataclass(frozen=True)
class TableModel:
    """The table's colour direction (unit RGB) and its brightness along it per pixel."""

    direction: np.ndarray
    level: np.ndarray  # (H, W) float32, brightness of the bare table under each pixel
    grey: float  # median grey level of the table (the light/dark rule's reference)


@dataclass(frozen=True)
class Blob:
    """One object candidate: its image mask (a crop at ``offset`` = (x, y)), whether it is
    a container (its filled outline) or a dragged object, and for a dragged object the
    index of the container blob it lies in (``None`` on the table). ``core``, when set, is
    another reading of the mask to try: without the merely lighter pixels beyond its
    coloured ones (:func:`without_light_fringe`)."""

    mask: np.ndarray
    offset: tuple[int, int]
    container: bool
    inside: int | None = None
    core: np.ndarray | None = None

    def box(self) -> tuple[int, int, int, int]:
        """(x1, y1, x2, y2) of the mask's pixels in the image, exclusive at the far side."""
        ys, xs = np.nonzero(self.mask)
        x0, y0 = self.offset
        return int(xs.min()) + x0, int(ys.min()) + y0, int(xs.max()) + x0 + 1, int(ys.max()) + y0 + 1


def has_depth(depth: np.ndarray, min_fraction: float = 0.05) -> bool:
    """Whether a depth image holds readings (a demo frame's is all zero)."""
    step = depth[::4, ::4]
    return float(np.count_nonzero(step)) >= min_fraction * step.size


def smoothed(rgb: np.ndarray, sigma: float) -> np.ndarray:
    """The image as float32 with sensor noise blurred away."""
    f = rgb.astype(np.float32)
    return cv2.GaussianBlur(f, (0, 0), sigma) if sigma > 0 else f


def table_model(image: np.ndarray, block: int = 16) -> TableModel:
    """Fit the table's colour and brightness surface to a (smoothed, float) RGB image."""
    h, w = image.shape[:2]
    bh, bw = h // block, w // block
    # block medians over a quarter of each block's pixels: texture, holes and noise gone
    cells = image[: bh * block : 2, : bw * block : 2].reshape(bh, block // 2, bw, block // 2, 3)
    med = _median_last(np.ascontiguousarray(cells.transpose(0, 2, 4, 1, 3)).reshape(bh, bw, 3, -1))
    flat = med.reshape(-1, 3)
    colour = np.median(flat, axis=0)
    direction = colour / max(float(np.linalg.norm(colour)), 1e-6)
    level = flat @ direction
    chroma = np.linalg.norm(flat - level[:, None] * direction, axis=1) / np.maximum(level, 1e-6)
    typical = float(np.median(level))
    good = (chroma < 0.15) & (level > 0.6 * typical) & (level < 1.6 * typical)
    vv, uu = np.mgrid[0:bh, 0:bw].astype(np.float64)
    u = ((uu + 0.5) * block / w - 0.5).ravel()
    v = ((vv + 0.5) * block / h - 0.5).ravel()
    basis = np.stack([np.ones_like(u), u, v, u * u, u * v, v * v], axis=1)
    target = np.log(np.maximum(level, 1e-3))
    coef = np.zeros(6)
    coef[0] = np.log(max(typical, 1e-3))
    for _ in range(3):
        if good.sum() < 12:
            break
        coef, *_ = np.linalg.lstsq(basis[good], target[good], rcond=None)
        resid = target - basis @ coef
        spread = 1.4826 * float(np.median(np.abs(resid[good]))) + 0.02
        good = good & (np.abs(resid) < 3 * spread)
    # evaluate the surface per pixel: the terms of one coordinate along a row or column,
    # only the cross term over the whole image (0.6 ms, where a grid of each took 2.5)
    pu = (np.arange(w, dtype=np.float32) + 0.5) / w - 0.5
    pv = (np.arange(h, dtype=np.float32) + 0.5) / h - 0.5
    c = coef.astype(np.float32)
    exponent = np.outer(c[4] * pv, pu)
    exponent += (c[0] + c[1] * pu + c[3] * pu * pu)[None, :]
    exponent += (c[2] * pv + c[5] * pv * pv)[:, None]
    surface = cv2.exp(exponent)
    grey_cells = flat[good] if good.any() else flat
    grey = float(np.median(grey_cells @ np.array([0.299, 0.587, 0.114])))
    return TableModel(direction.astype(np.float32), surface.astype(np.float32), grey)


def _median_last(values: np.ndarray) -> np.ndarray:
    """``np.median`` over the last, contiguous axis. Sorting the short rows (numpy's SIMD
    sort) is faster than partitioning them: 0.5 ms for a frame's 4800 blocks, against 3.8."""
    k = values.shape[-1]
    middle = np.sort(values, axis=-1)[..., (k - 1) // 2 : k // 2 + 1]
    return np.mean(middle, axis=-1)


def relative_to(image: np.ndarray, direction: np.ndarray, level: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(ratio, chroma) of every pixel against a colour ``direction`` of brightness ``level``."""
    # OpenCV's per-pixel arithmetic, the same numbers as numpy's in 2 ms against 5
    shape = image.shape[:2]
    along = cv2.transform(image, direction.reshape(1, 3).astype(np.float32)).reshape(shape)
    power = cv2.transform(cv2.multiply(image, image), np.ones((1, 3), np.float32)).reshape(shape)
    chroma = cv2.sqrt(cv2.max(cv2.subtract(power, cv2.multiply(along, along)), 0.0))
    level = cv2.max(level, 1.0)
    return cv2.divide(along, level), cv2.divide(chroma, level)


def _touches_border(stats_row: np.ndarray, w: int, h: int) -> bool:
    x, y, bw, bh = stats_row[:4]
    return x <= 0 or y <= 0 or x + bw >= w or y + bh >= h


def _piece_touches_border(mask: np.ndarray, offset: tuple[int, int], w: int, h: int) -> bool:
    ys, xs = np.nonzero(mask)
    xs, ys = xs + offset[0], ys + offset[1]
    return bool(xs.min() <= 0 or ys.min() <= 0 or xs.max() >= w - 1 or ys.max() >= h - 1)


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """The mask with every enclosed hole filled (uint8 0/255)."""
    padded = np.pad(mask, 1)
    flood = padded.copy()
    ff = np.zeros((flood.shape[0] + 2, flood.shape[1] + 2), np.uint8)
    cv2.floodFill(flood, ff, (0, 0), 255)
    holes = cv2.bitwise_not(flood)[1:-1, 1:-1]
    return cv2.bitwise_or(mask, holes)


def segment_colour(
    image: np.ndarray,
    container_area_px: float,
    dragged_area_px: tuple[float, float],
    settings: ColourSettings = ColourSettings(),
) -> tuple[list[Blob], TableModel]:
    """Object candidates of a depthless frame (:func:`smoothed`) and the table model they
    were found against.

    ``container_area_px`` is the smallest container's footprint in pixels (larger
    components are containers); ``dragged_area_px`` the (smallest, largest) dragged
    object's, which bound what a dragged blob may be.
    """
    h, w = image.shape[:2]
    table = table_model(image)
    ratio, chroma = relative_to(image, table.direction, table.level)
    coloured = chroma > settings.chroma_min
    col = coloured | (ratio > settings.light_ratio)
    # containers are large: they are found on a coarser view, where a dark container on a
    # dark table in dim light is not broken up by sensor and compression noise
    sigma = settings.container_sigma
    ratio_s = cv2.GaussianBlur(ratio, (0, 0), sigma)
    chroma_s = cv2.GaussianBlur(chroma, (0, 0), sigma)
    fg = (chroma_s > settings.chroma_min) | (ratio_s > settings.light_ratio) | (ratio_s < settings.dark_ratio)
    k9 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (9, 9))
    big = cv2.morphologyEx(fg.astype(np.uint8), cv2.MORPH_OPEN, k9)
    n, labels, stats, _ = components(big, 8)
    blobs: list[Blob] = []
    foreign = np.zeros((h, w), bool)  # inside containers: what is not the container's colour
    inside = np.zeros((h, w), bool)
    for label in range(1, n):
        if stats[label, cv2.CC_STAT_AREA] < 0.5 * container_area_px:
            continue
        # an arm reaching over a container joins it to the border, a hand between two
        # containers joins them; each container's own colour leaves the rest out, and
        # what still touches the border is no container
        for blob in _containers(
            image, table.level, ratio_s, chroma, labels == label, stats[label], settings, container_area_px
        ):
            x0, y0 = blob.offset
            mh, mw = blob.mask.shape
            filled = blob.mask > 0
            if _piece_touches_border(blob.mask, blob.offset, w, h):
                continue
            inside[y0 : y0 + mh, x0 : x0 + mw] |= filled
            unlike = _unlike_floor(
                image[y0 : y0 + mh, x0 : x0 + mw], ratio[y0 : y0 + mh, x0 : x0 + mw], blob, settings
            )
            foreign[y0 : y0 + mh, x0 : x0 + mw] |= filled & ~blob.own if unlike is None else unlike
            blobs.append(Blob(blob.mask, blob.offset, True))
    # dragged objects: off the table's colour outside containers, off the container's inside
    small = np.where(inside, foreign, col).astype(np.uint8)
    small = cv2.morphologyEx(small, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, labels, stats, _ = components(small, 8)
    lo, hi = dragged_area_px
    containers = list(blobs)
    for label in range(1, n):
        area = stats[label, cv2.CC_STAT_AREA]
        if area < 0.3 * lo:
            continue
        x, y, bw, bh = (int(v) for v in stats[label, :4])
        mask = (labels[y : y + bh, x : x + bw] == label).astype(np.uint8) * 255
        pieces = [(mask, (x, y))]
        if area > 1.25 * hi or _touches_border(stats[label], w, h):
            # touching objects, or an object under the demonstrator's hand: cut them
            # apart at colour edges; pieces on the border are the arm
            pieces = split_at_edges(mask, (x, y), image, 0.3 * lo)
        for piece, offset in pieces:
            if cv2.countNonZero(piece) > 2.2 * hi:  # larger than any object: an arm, a sleeve
                continue
            if _piece_touches_border(piece, offset, w, h):
                continue
            core = None
            if len(pieces) == 1 and not inside[y : y + bh, x : x + bw].any():
                core = without_light_fringe(piece, coloured[y : y + bh, x : x + bw])
            blobs.append(Blob(piece, offset, False, _container_under(piece, offset, containers), core))
    return blobs, table


#: of a part found by its colour, the merely lighter pixels this far (px) from its coloured
#: ones are still its own (its lit edge)
LIGHT_FRINGE_PX = 2


def without_light_fringe(mask: np.ndarray, coloured: np.ndarray) -> np.ndarray | None:
    """A table component found mostly by its colour (``coloured``: off the table's colour),
    without what is only lighter than the table beyond its coloured pixels; None when that
    leaves it as it is, or it is not mostly coloured. In dim light a streak of wood grain
    is as much lighter than the smooth table model as a part, and joined to a grey part
    beside it, it makes the part no catalogue shape; but a pale part on a dark table is
    lighter over much of its face than it is coloured, so the detector reads both."""
    own = (mask > 0) & coloured
    if np.count_nonzero(own) < 0.5 * cv2.countNonZero(mask):
        return None  # a light part on a table of its colour: lighter is all it is
    size = 2 * LIGHT_FRINGE_PX + 1
    near = cv2.dilate(own.astype(np.uint8), np.ones((size, size), np.uint8))
    core = cv2.bitwise_and(mask, mask, mask=near)
    return core if cv2.countNonZero(core) < cv2.countNonZero(mask) else None


def split_at_edges(
    mask: np.ndarray, offset: tuple[int, int], image: np.ndarray, min_area: float
) -> list[tuple[np.ndarray, tuple[int, int]]]:
    """Split a blob of touching objects where the colour changes sharply (their outlines,
    a top face's edge against its side): the pieces larger than ``min_area``, grown back
    over the edges within the blob."""
    x, y = offset
    h, w = mask.shape
    crop = image[y : y + h, x : x + w]
    gx = cv2.Sobel(crop, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(crop, cv2.CV_32F, 0, 1, ksize=3)
    grad = np.sqrt((gx * gx + gy * gy).sum(axis=2))
    intensity = np.sqrt((crop * crop).sum(axis=2))
    reference = float(np.median(intensity[mask > 0]))
    interior = (mask > 0) & (grad < 0.6 * reference)
    interior = cv2.morphologyEx(interior.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, labels, stats, _ = components(interior, 4)
    keep = [i for i in range(1, n) if stats[i, cv2.CC_STAT_AREA] >= min_area]
    if len(keep) < 2:
        return [(mask, offset)]
    # grow the pieces back over the edge pixels, each to its nearest piece
    seeds = np.zeros((h, w), np.int32)
    for j, i in enumerate(keep, start=1):
        seeds[labels == i] = j
    dist_labels = np.zeros((h, w), np.int32)
    _, nearest = cv2.distanceTransformWithLabels(
        (seeds == 0).astype(np.uint8), cv2.DIST_L2, 3, labelType=cv2.DIST_LABEL_PIXEL
    )
    seed_ids = seeds[seeds > 0]
    order = np.zeros(int(nearest.max()) + 1, np.int32)
    order[nearest[seeds > 0]] = seed_ids
    dist_labels = order[nearest]
    out = []
    for j in range(1, len(keep) + 1):
        piece = ((dist_labels == j) & (mask > 0)).astype(np.uint8) * 255
        out.append((piece, offset))
    return out


@dataclass(frozen=True)
class _ContainerBlob:
    mask: np.ndarray
    own: np.ndarray
    offset: tuple[int, int]


#: the walls' shaded faces lie within half this (px) of a light container's floor edge
WALL_BAND_PX = 21


def _unlike_floor(
    crop: np.ndarray, ratio: np.ndarray, blob: _ContainerBlob, settings: ColourSettings
) -> np.ndarray | None:
    """Inside a light container, what differs from its floor: a hue off the floor's own
    colour (a pink part on a white floor is within the container's colour tolerance, which
    must allow for the shading of its walls), or clearly darker (a grey object on a white
    floor shares the floor's colour, not its brightness); shadows and the walls' shaded
    faces are neither. ``None`` for a dark container: on its floor noise is as large as
    such a step, and only the container's colour tolerance can tell an object."""
    filled = blob.mask > 0
    inner = cv2.erode(blob.mask, np.ones((7, 7), np.uint8)) > 0  # not the rim and its edge
    floor = inner & blob.own
    if not floor.any():
        return None
    level = float(np.median(ratio[floor]))
    if level < settings.light_ratio:
        return None
    floor_colour = np.median(crop[floor], axis=0)
    direction = floor_colour / max(float(np.linalg.norm(floor_colour)), 1e-6)
    along = crop @ direction
    off = np.sqrt((np.einsum("...c,...c->...", crop, crop) - along * along).clip(0))
    off_floor = off / np.maximum(along, 1.0)  # chroma over brightness, against the floor's colour
    hued = _hued(off_floor, inner, settings.floor_chroma)
    # the walls' shaded faces lie in a band along them: what is darker there is no object
    # (an object against a wall is found by the rest of it)
    off_walls = cv2.erode(inner.astype(np.uint8), np.ones((WALL_BAND_PX, WALL_BAND_PX), np.uint8)) > 0
    dark = (off_walls & (ratio < settings.floor_dark * level)).astype(np.uint8)
    dark = cv2.morphologyEx(dark, cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
    # nor is what runs into an object found by its colour (that object's shaded sides)
    hue = filled & (off_floor > settings.own_chroma)
    coloured = cv2.dilate((hue | hued).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    n, labels = cv2.connectedComponents(dark, connectivity=8)
    if n < 2:
        return hued
    bad = np.unique(labels[coloured & (dark > 0)])
    keep = np.ones(n, bool)
    keep[0] = False
    keep[bad] = False
    return hued | keep[labels]


def _hued(off_floor: np.ndarray, inner: np.ndarray, threshold: float) -> np.ndarray:
    """The objects whose hue is off the floor's (``off_floor``: chroma over brightness
    against the floor's colour) by more than ``threshold``, each cut at half its own
    hue: the floor is lit and its colour well measured, so a low threshold finds even a
    pale part, but blurred into the floor a part's edge (and a letter's narrow gaps) is
    that pale too."""
    found = (inner & (off_floor > threshold)).astype(np.uint8)
    found = cv2.morphologyEx(found, cv2.MORPH_OPEN, np.ones((5, 5), np.uint8))
    n, labels = cv2.connectedComponents(found, connectivity=8)
    out = np.zeros(inner.shape, bool)
    for i in range(1, n):
        part = labels == i
        cut = max(threshold, 0.5 * float(np.percentile(off_floor[part], 90)))
        out |= part & (off_floor > cut)
    return out


def _colours(crop: np.ndarray, comp: np.ndarray, min_count: float) -> list[np.ndarray]:
    """The main colours of a component, most common first: its median, and when it mixes
    surfaces (a container and a hand, two containers), the centres of up to three colour
    clusters holding at least ``min_count`` pixels."""
    pixels = crop[comp]
    colours = [_median_last(np.ascontiguousarray(pixels.T))]
    step = max(1, len(pixels) // 3000)  # a sample is enough to find the colours
    sample = np.ascontiguousarray(pixels[::step], dtype=np.float32)
    if len(sample) < 30:
        return colours
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 10, 1.0)
    cv2.setRNGSeed(0)  # the same frame gives the same clusters
    _, labels, centres = cv2.kmeans(sample, 3, None, criteria, 2, cv2.KMEANS_PP_CENTERS)
    counts = np.bincount(labels.ravel(), minlength=3) * step
    for i in np.argsort(-counts):
        if counts[i] >= min_count:
            colours.append(centres[i].astype(np.float64))
    return colours


def _containers(
    image: np.ndarray,
    table_level: np.ndarray,
    table_ratio: np.ndarray,
    table_chroma: np.ndarray,
    component: np.ndarray,
    stats_row: np.ndarray,
    settings: ColourSettings,
    area_px: float,
) -> list[_ContainerBlob]:
    """Containers from a large foreground component: for each of its main colours, the
    pieces of that colour as large as a container, filled."""
    x, y, bw, bh = (int(v) for v in stats_row[:4])
    pad = 2
    h, w = component.shape
    x0, y0 = max(x - pad, 0), max(y - pad, 0)
    x1, y1 = min(x + bw + pad, w), min(y + bh + pad, h)
    comp = component[y0:y1, x0:x1]
    crop = image[y0:y1, x0:x1]
    level = table_level[y0:y1, x0:x1]
    against_table = table_ratio[y0:y1, x0:x1]
    off_table = table_chroma[y0:y1, x0:x1]
    found: list[_ContainerBlob] = []
    taken = np.zeros(comp.shape, bool)
    power = np.einsum("...c,...c->...", crop, crop)  # the same for every colour tried
    for colour in _colours(crop, comp, 0.3 * area_px):
        own = _own(crop, power, comp, colour, level, settings)
        if not own.any():
            continue
        # a container whose colour is off the table's (a black one on a green mat) does not
        # own the table-coloured shadow it casts
        typical = float(np.median(off_table[own]))
        if typical > 0.1:
            own &= off_table > 0.5 * typical
        for piece in _pieces(own, area_px):
            if taken[piece].mean() > 0.5:
                continue  # the same surface again, from another of the component's colours
            taken |= piece
            for outline in _outlines(piece, against_table, area_px):
                # what lies inside is told by the container's own colour, lit rim included
                found.append(_ContainerBlob(outline, own & (outline > 0), (x0, y0)))
    return found


#: a container piece larger than this times the smallest container's footprint is more than
#: one container, or a container and its shadow
MAX_CONTAINER_AREA = 1.3


def _outlines(piece: np.ndarray, ratio: np.ndarray, area_px: float) -> list[np.ndarray]:
    """The filled outlines of the containers a piece of one colour holds: itself, or when
    it is too large for one, what is left without the shadows (a dark container joined by
    its own shadow, or two by theirs), each at least half a container's footprint."""
    filled = _outline(piece, area_px)
    outlines = [filled]
    if cv2.countNonZero(filled) > MAX_CONTAINER_AREA * area_px:
        body = _without_shadow(piece, ratio)
        outlines = [_outline(p, area_px) for p in _pieces(body, area_px)]
    return [o for o in outlines if cv2.countNonZero(o) >= 0.5 * area_px]


#: a container's outline is its piece's convex hull when that adds at most this fraction
BAY_LIMIT = 0.25


def _outline(piece: np.ndarray, area_px: float) -> np.ndarray:
    """A container's filled outline (uint8 0/255): its piece with the holes filled, and the
    bays closed that a shadow across its floor or fingers on its rim cut into it (an
    object there would otherwise be outside the container); containers are convex. A bay
    may be deep (a shadow across a floor and the part on it) while the hull is still no
    larger than one container (``area_px``, the smallest's footprint): it is closed too."""
    filled = fill_holes(piece.astype(np.uint8) * 255)
    points = outline_points(filled)
    if points is None:
        return filled
    hull = np.zeros_like(filled)
    cv2.fillConvexPoly(hull, cv2.convexHull(points), 255)
    size = cv2.countNonZero(hull)
    if size > (1 + BAY_LIMIT) * cv2.countNonZero(filled) and size > MAX_CONTAINER_AREA * area_px:
        return filled  # not one container with a bay: leave it to the size checks
    return hull


def _pieces(own: np.ndarray, area_px: float) -> list[np.ndarray]:
    """The connected pieces of a container's colour mask that may be a container."""
    own_u8 = cv2.morphologyEx(own.astype(np.uint8) * 255, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    n, labels, stats, _ = components(own_u8, 8)
    return [labels == i for i in range(1, n) if stats[i, cv2.CC_STAT_AREA] >= 0.3 * area_px]


#: a dark piece is a container and its shadow when its pixels fall into two brightness
#: groups, the darker one at most this fraction of the lighter one's brightness
SHADOW_SPLIT = 0.7


def _without_shadow(own: np.ndarray, ratio: np.ndarray) -> np.ndarray:
    """A dark container's pixels without the shadow it casts (and that of a neighbour),
    when they are clearly two groups by brightness (``ratio`` to the table): a black
    container and its shadow share a colour, not a brightness, and joined they make one
    piece too large for a container, or two containers one."""
    values = ratio[own]
    if values.size < 100 or float(np.median(values)) > 1.0:
        return own  # only dark pieces cast a look-alike shadow
    scaled = np.clip(values * 255.0, 0, 255).astype(np.uint8).reshape(-1, 1)
    cut, _ = cv2.threshold(scaled, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    cut /= 255.0
    dark, light = values[values < cut], values[values >= cut]
    if dark.size < 0.3 * values.size or light.size == 0:
        return own
    if float(np.mean(dark)) > SHADOW_SPLIT * float(np.mean(light)):
        return own  # one surface, however shaded
    return own & (ratio < cut)


def _own(
    crop: np.ndarray,
    power: np.ndarray,
    comp: np.ndarray,
    colour: np.ndarray,
    level: np.ndarray,
    settings: ColourSettings,
) -> np.ndarray:
    """The pixels of ``comp`` of a container's ``colour`` (``power``: each pixel's squared
    colour norm)."""
    norm = max(float(np.linalg.norm(colour)), 1e-6)
    direction = colour / norm
    along = crop @ direction
    off = np.sqrt((power - along * along).clip(0))
    # hue is judged relative to the pixel's own brightness, brightness relative to the
    # container's, but neither finer than the table's brightness: a black container's
    # colour is mostly noise, which must not make its pixels foreign
    lo, hi = settings.own_ratio
    close = ((along > lo * norm) & (along < hi * norm)) | (
        np.abs(along - norm) < 0.35 * np.maximum(level, norm)
    )
    return comp & (off < settings.own_chroma * np.maximum(along, level)) & close


def _container_under(mask: np.ndarray, offset: tuple[int, int], containers: list[Blob]) -> int | None:
    """The index of the container whose filled outline holds most of ``mask``."""
    ys, xs = np.nonzero(mask)
    xs, ys = xs + offset[0], ys + offset[1]
    for i, c in enumerate(containers):
        cx, cy = c.offset
        ch, cw = c.mask.shape
        inside = (xs >= cx) & (xs < cx + cw) & (ys >= cy) & (ys < cy + ch)
        if inside.mean() < 0.8:
            continue
        if (c.mask[ys[inside] - cy, xs[inside] - cx] > 0).mean() > 0.8:
            return i
    return None
