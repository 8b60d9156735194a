"""Where the demo's objects went: on the table or into a container, read from START and END.

The changes head (:mod:`.changes`) counts the regions of the table that differ between
the first and the last frame, on the key-frame finder's 96 px samples, where a part is
2-3 pixels wide. That count tells how many objects moved, not where they went, and where
is what tells a rearrangement (every object to a free spot on the table) from a
same-shape demo (every object of a shape into one container), or a follow-motion demo
(one object across the table) from a simple one (one object into a container). The
TimeSformer trained on 40 demos a type confuses exactly those pairs.

Here START and END are shrunk to a square of a few hundred pixels in colour (at
``ANALYSIS_PX``, 192, a part is about 5 pixels, a container 25-35) and each region that
differs between them is read:

- **left** or **arrived**: whether something distinct from its surroundings was there in
  START and is not in END (an object left), or the other way round (an object arrived);
  both or neither: ``changed`` (an object replaced by another, or a shadow);
- **container score**: how far the colour around the region is, in START, from the
  table's own colour there, in units of a share of the frame's contrast (the change
  level without its floor, which in dim light would shrink the scores: parts put into a
  container scored 0.7-1.0 there). The table's colour at a point is the median over a
  window wider than a container, so a slow light gradient or a textured table reads as
  table and a container's floor does not. Around an object on the table the score is near
  0; around one in a container above 1.

From those, ``PLACE_FEATURES`` numbers: how many regions of each kind are on the table
and in a container, and the highest container scores of the regions left and arrived.

A reading can be made at other sizes than ``ANALYSIS_PX`` (:func:`scale`): the pixel
sizes below are given at ANALYSIS_PX and scale with it. The changes head reads at the
sizes its weights name (:data:`.changes.PLACE_SCALES`): at 10 demos a type, 256 and 320
px together told 2 points more demos apart than 192 alone (session 17), since adjacent
parts that merge into one region at one size part at another.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from mlmd.keyframes import change_level, contrast_share, shrink_each

#: the reference size (pixels, square) of the reading: the pixel sizes below are at it
ANALYSIS_PX = 192
#: the sizes a reading may be made at (:func:`scale`)
SCALE_RANGE = (64, 1024)
#: a changed region smaller than this (pixels at ANALYSIS_PX) is noise
MIN_REGION_PX = 24
#: the ring around a region that tells what it lies on (diameter of the dilation, pixels)
RING_PX = 13
#: the window of the table's own colour (pixels at ANALYSIS_PX): wider than a container,
#: so that its median is table; found at a quarter of the size, where it costs 0.1 ms, not 2
TABLE_WINDOW_PX = 84
TABLE_SCALE = 4
#: a region whose ring differs from the table by more than this (the container score) is in a container
IN_CONTAINER = 1.0
#: container scores are clipped here (one far-off colour would otherwise dominate the head)
MAX_SCORE = 4.0
#: how many of the highest scores of regions left and arrived the features keep
SCORES_KEPT = 3
KINDS = ("left", "arrived", "changed")
PLACE_FEATURES = 2 * len(KINDS) + 2 * SCORES_KEPT


@dataclass(frozen=True)
class Scale:
    """The size (pixels, square) START and END are read at, and the pixel sizes of the
    reading there: ``MIN_REGION_PX``, ``RING_PX`` and ``TABLE_WINDOW_PX`` scaled from
    ANALYSIS_PX (areas by its square)."""

    px: int
    min_region: int
    ring: int
    table_window: int


def scale(px: int) -> Scale:
    """The reading at ``px`` (ValueError outside ``SCALE_RANGE``)."""
    lo, hi = SCALE_RANGE
    if not isinstance(px, int) or not lo <= px <= hi:
        raise ValueError(f"a place reading's size must be a whole number of pixels in [{lo}, {hi}]: {px!r}")
    f = px / ANALYSIS_PX
    return Scale(px, round(MIN_REGION_PX * f * f), round(RING_PX * f) | 1, round(TABLE_WINDOW_PX * f))


@dataclass(frozen=True)
class ChangedPlace:
    """One region that differs between START and END: what happened there (``KINDS``), its
    container score (see the module docstring) and its area in pixels at the reading's size."""

    kind: str
    container_score: float
    area: int

    @property
    def in_container(self) -> bool:
        return self.container_score > IN_CONTAINER


def analysis_frame(small: np.ndarray) -> np.ndarray:
    """A colour frame, shrunk (:func:`mlmd.keyframes.shrink`), lightly blurred (float32)."""
    return cv2.GaussianBlur(small.astype(np.float32), (5, 5), 0)


def changed_places(start_bgr: np.ndarray, end_bgr: np.ndarray, px: int = ANALYSIS_PX) -> list[ChangedPlace]:
    """Every region that differs between a demo's first and last frames, read at ``px``."""
    return places_at(start_bgr, end_bgr, (px,))[0]


def places_at(start_bgr: np.ndarray, end_bgr: np.ndarray, sizes: Sequence[int]) -> list[list[ChangedPlace]]:
    """:func:`changed_places` at each of ``sizes``, in their order; each frame is shrunk
    down one pyramid for all of them (at 256 and 320 px from 640, a halving saved)."""
    ats = [scale(px) for px in sizes]
    starts, ends = shrink_each(start_bgr, sizes), shrink_each(end_bgr, sizes)
    return [_read(analysis_frame(starts[at.px]), analysis_frame(ends[at.px]), at) for at in ats]


def _read(start: np.ndarray, end: np.ndarray, at: Scale) -> list[ChangedPlace]:
    """The changed places of START and END already shrunk to ``at.px`` and blurred."""
    start_grey, end_grey = _grey(start), _grey(end)
    level = change_level(start_grey)
    unit = max(1.0, contrast_share(start_grey))  # of the container score
    mask = (np.abs(start_grey - end_grey) > level).astype(np.uint8)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    table = _table_colour(start, at.table_window)
    grow = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (at.ring, at.ring))
    places = []
    pad = at.ring // 2 + 1
    for k in range(1, count):
        area = int(stats[k, cv2.CC_STAT_AREA])
        if area < at.min_region:
            continue
        # the region's box, grown by the ring: a few hundred pixels instead of the frame
        x, y, w, h = (int(v) for v in stats[k, :4])
        box = np.s_[max(0, y - pad) : y + h + pad, max(0, x - pad) : x + w + pad]
        region = labels[box] == k
        ring = (cv2.dilate(region.astype(np.uint8), grow) > 0) & (mask[box] == 0)
        if not ring.any():
            continue
        there_before = _distinct(start[box], region, ring, level)
        there_after = _distinct(end[box], region, ring, level)
        kind = "changed" if there_before == there_after else "left" if there_before else "arrived"
        off_table = np.abs(np.median(start[box][ring], axis=0) - np.median(table[box][ring], axis=0)).max()
        places.append(ChangedPlace(kind, min(MAX_SCORE, float(off_table) / unit), area))
    return places


def place_features(places: list[ChangedPlace]) -> np.ndarray:
    """The ``PLACE_FEATURES`` numbers of a demo's changed places (float32): the count of
    each kind on the table and in a container, then the highest container scores of the
    regions left and of those arrived (-2 where there are fewer)."""
    counts = np.zeros((len(KINDS), 2))
    for p in places:
        counts[KINDS.index(p.kind), int(p.in_container)] += 1
    scores = []
    for kind in ("left", "arrived"):
        top = sorted((p.container_score for p in places if p.kind == kind), reverse=True)[:SCORES_KEPT]
        scores += top + [-2.0] * (SCORES_KEPT - len(top))
    return np.concatenate([np.minimum(counts.ravel(), 6) / 3, scores]).astype(np.float32)


def _grey(frame: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)


def _table_colour(frame: np.ndarray, window_px: int) -> np.ndarray:
    """The table's colour at every pixel: the median over about ``window_px``, per channel."""
    side = frame.shape[0] // TABLE_SCALE
    small = cv2.resize(np.clip(frame, 0, 255).astype(np.uint8), (side, side), interpolation=cv2.INTER_AREA)
    window = window_px // TABLE_SCALE | 1  # odd
    median = np.dstack([cv2.medianBlur(small[..., c], window) for c in range(3)])
    return cv2.resize(median, frame.shape[1::-1], interpolation=cv2.INTER_LINEAR).astype(np.float32)


def _distinct(frame: np.ndarray, region: np.ndarray, ring: np.ndarray, level: float) -> bool:
    """Whether the region's mean colour stands out from its ring's (something is there)."""
    return bool(np.abs(frame[region].mean(axis=0) - frame[ring].mean(axis=0)).max() > level)
