"""The classical detector's path for captures without depth: colour blobs on the table plane.

Demo key frames carry no depth. Their objects lie still on the table (or on a container's
floor), so each blob from :mod:`.colour_segment` is a prism on a known plane: its top
face (see :mod:`.planar`) is classified against the catalogue's shapes like a top face
from depth, and its position is the top face's centre on the plane ``z = table (+ the
container's floor) + the class's catalogue height``. Heights are the catalogue's for
dragged objects and 0 for base objects (paper 3.2).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from mlmd.config import CellConfig
from mlmd.model import Category, DetectedObject, SceneCapture
from mlmd.shapes import shape_of

from . import geometry
from .categories import category_of
from .colour_segment import Blob, ColourSettings, segment_colour, smoothed
from .planar import bright_top, measure_flat, swept_top
from .shape_features import ShapeMatch, Template, classify, describe

_FIRST_GUESS_HEIGHT = 0.02  # m: a dragged object's top before its class is known
#: A container's measured size over its class's: partly covered by fingers, it is a little
#: smaller; instances vary by about 5 %.
_CONTAINER_SIZE = (0.85, 1.2)


@dataclass(frozen=True)
class ColourDetection:
    """What the depthless path needs besides the capture (set once by the detector)."""

    cell: CellConfig
    templates: Sequence[Template]
    appearance: Mapping[str, str]
    light_threshold: float
    min_score: float
    max_distance: float
    geometry: geometry.Settings
    colour: ColourSettings


def pixels_per_m2(capture: SceneCapture, table_z: float) -> float:
    """Image pixels per square metre of table near the image centre."""
    k = capture.intrinsics
    maps = geometry.camera_maps(k, capture.camera_pose, float(table_z))
    depth = float(maps.table_depth[int(k.cy), int(k.cx)])
    return (k.fx / depth) * (k.fy / depth)


def _footprint_area(name: str) -> float:
    outline = shape_of(name).outline
    x, y = outline[:, 0], outline[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def detect_without_depth(capture: SceneCapture, job: ColourDetection) -> tuple[DetectedObject, ...]:
    """Objects of a capture whose depth image is empty."""
    cell = job.cell
    table_z = cell.table.height
    scale = pixels_per_m2(capture, table_z)
    names = [t.class_name for t in job.templates]
    containers = [n for n in names if shape_of(n).container]
    dragged = [n for n in names if not shape_of(n).container]
    container_px = min((_footprint_area(n) for n in containers), default=1.0) * scale
    dragged_px = (
        min((_footprint_area(n) for n in dragged), default=0.0) * scale,
        max((_footprint_area(n) for n in dragged), default=0.0) * scale,
    )
    image = smoothed(capture.rgb, job.colour.blur_sigma)
    blobs, table = segment_colour(image, container_px, dragged_px, job.colour)
    container_templates = [t for t in job.templates if t.class_name in containers]
    dragged_templates = [t for t in job.templates if t.class_name in dragged]
    found: list[DetectedObject | None] = []
    for blob in blobs:
        if blob.container:
            obj = _one(blob, capture, image, table_z, table.grey, container_templates, job)
            if obj is None:
                # fingers resting on a container's edge cut bays into it: its convex hull
                obj = _one(convex(blob), capture, image, table_z, table.grey, container_templates, job)
            found.append(obj)
    for blob in blobs:
        if blob.container:
            continue
        floor = table_z
        if blob.inside is not None and found[blob.inside] is not None:
            floor += shape_of(found[blob.inside].class_name).floor
        found.append(_one(blob, capture, image, floor, table.grey, dragged_templates, job))
    return tuple(o for o in found if o is not None)


def convex(blob: Blob) -> Blob:
    """The blob with its mask's convex hull for its mask."""
    points = geometry.outline_points(blob.mask)
    hull = np.zeros_like(blob.mask)
    if points is not None:
        cv2.fillConvexPoly(hull, cv2.convexHull(points), 255)
    return dataclasses.replace(blob, mask=hull)


def _one(
    blob: Blob,
    capture: SceneCapture,
    image: np.ndarray,
    z0: float,
    table_grey: float,
    templates: Sequence[Template],
    job: ColourDetection,
) -> DetectedObject | None:
    """Classify and place one blob. A dragged object's top face is read two ways, by its
    brightness and by its silhouette's geometry, and the one closer to a catalogue shape
    wins: a shadow across the top (the demonstrator's hand) defeats the first, sides that
    differ from the table too little in colour defeat the second. A blob with a ``core``
    is read as that too."""
    if not templates:
        return None
    views = [blob] if blob.core is None else [blob, dataclasses.replace(blob, mask=blob.core, core=None)]
    readings = [
        (reading, view)
        for view in views
        for top in _tops(view)
        if (reading := _classified(view, top, capture, image, z0, table_grey, templates, job)) is not None
    ]
    if not readings:
        return None
    (match, m, features), view = min(readings, key=lambda r: r[0][0].distances[r[0][0].class_name])
    if match.score < job.min_score or match.distances[match.class_name] > job.max_distance:
        return None
    if blob.container and not _container_sized(features, match.class_name, templates):
        return None
    category = category_of(job.cell.classes, match.class_name)
    if (category == Category.BASE) != blob.container:  # a container blob holds a container
        return None
    return geometry.detected_object(
        m, match.class_name, category, match.score, capture, z0, job.geometry, _box(view)
    )


TopFace = Callable[[Blob, SceneCapture, np.ndarray, float, float], np.ndarray]


def _classified(
    blob: Blob,
    top_of: TopFace,
    capture: SceneCapture,
    image: np.ndarray,
    z0: float,
    table_grey: float,
    templates: Sequence[Template],
    job: ColourDetection,
) -> tuple[ShapeMatch, geometry.Measurement, np.ndarray] | None:
    """(match, measurement, features) of a blob whose top face ``top_of`` finds; the height
    is guessed, the blob classified, then measured again at its class's height."""
    height = max(shape_of(t.class_name).height for t in templates) if blob.container else _FIRST_GUESS_HEIGHT
    box = _box(blob)
    for _ in range(2):
        top = top_of(blob, capture, image, z0, height)
        m = measure_flat(
            top, blob.offset, z0 + height, height, capture, table_grey, box, job.geometry.shape_resolution
        )  # type: ignore[arg-type]
        if m is None:
            return None
        features = describe(m.shape_mask, m.shape_resolution)
        if features is None:
            return None
        match = classify(features, m.brightness, templates, job.appearance, job.light_threshold)
        class_height = shape_of(match.class_name).height
        if abs(class_height - height) < 1e-4:
            break
        height = class_height
    return match, m, features


def _container_sized(features: np.ndarray, class_name: str, templates: Sequence[Template]) -> bool:
    """Whether a container blob is about its class's size: containers vary little in size,
    and a large blob of another make (a lid, a sheet of paper) must not pass for one."""
    mean = next(t.mean[0] for t in templates if t.class_name == class_name)
    return _CONTAINER_SIZE[0] <= float(features[0]) / mean <= _CONTAINER_SIZE[1]


def _box(blob: Blob) -> tuple[float, float, float, float]:
    x1, y1, x2, y2 = blob.box()
    return float(x1), float(y1), float(x2), float(y2)


def _tops(blob: Blob) -> tuple[TopFace, ...]:
    """The ways to find a blob's top face: a container's by geometry (its walls are its own
    colour), a dragged object's by brightness or by geometry."""
    return (_swept_top,) if blob.container else (_lit_top, _swept_top)


def _swept_top(blob: Blob, capture: SceneCapture, image: np.ndarray, z0: float, height: float) -> np.ndarray:
    return swept_top(blob.mask, blob.offset, z0, height, capture)


def _lit_top(blob: Blob, capture: SceneCapture, image: np.ndarray, z0: float, height: float) -> np.ndarray:
    x0, y0 = blob.offset
    h, w = blob.mask.shape
    return bright_top(blob.mask, image[y0 : y0 + h, x0 : x0 + w])
