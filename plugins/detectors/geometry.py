"""From pixels and depth to objects in the robot base frame, for both detectors.

* Heights by the paper's eq. (2), ``H_o = H_c - D(x, y)``, per pixel: ``H_c`` is the
  depth the bare table would read at that pixel (from the calibrated camera model,
  :func:`mlmd.camera.table_depth_m`, here for every pixel at once), ``D`` the measured
  depth. Depth is along the optical axis, so for a tilted camera the difference is scaled
  by the vertical component of the pixel's ray; for the top-down cell camera that factor
  is exactly 1 and eq. (2) holds as written.
* Segmentation in a top view: every pixel standing above the table is back-projected to
  the base frame and dropped into an orthographic grid on the table. There an object is
  its true footprint, whatever perspective does to its sides in the image, so objects
  a few millimetres apart stay apart. Each grid component is one footprint; its pixels
  in the image are found again through the grid. A footprint holding a second flat top
  face well below its highest (a letter pushed against a container's wall) is split in
  two by height; one holding two top faces of one height (two objects that touch) by
  which face each pixel is nearest.
* Each object's top face is the plateau of its highest pixels. It is a plane, so the
  image of it maps to the plane ``z = table + H_o`` by a homography, which gives its
  outline in metres: centre, footprint size, yaw and the mask the shape classifier reads.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from mlmd.camera import back_project, pixel_on_plane, project
from mlmd.components import StageError
from mlmd.model import CameraIntrinsics, Category, DetectedObject, Pose, SceneCapture


@dataclass(frozen=True)
class Settings:
    """Tunable numbers of the geometry, in metres (set from a detector's settings)."""

    min_height: float = 0.005  # what stands less than this above the table is table (a container's
    # floor is 2 mm thick; depth noise must not lift it above this)
    top_tolerance: float = 0.003  # pixels this close below the highest plateau are the top face
    grid_resolution: float = 0.001  # top-view grid for segmentation
    # metric grid of a top face for shape analysis: about half the simulated cell's camera
    # pixel on the table (0.92 mm); a finer grid only rasterises the same outline larger
    # (0.25 mm cost a key frame's detection 14 % more and found the same objects in 1486
    # demo key frames). The morphology of shape_features rounds to whole cells of it: at
    # 0.46 mm a dim letter E read as an A, at 0.4 and 0.5 it did not
    shape_resolution: float = 0.0005
    min_area: float = 60e-6  # m^2 of footprint; smaller components are noise
    crop_margin: float = 0.15  # crops add this fraction of the box on each side


@dataclass(frozen=True)
class CameraMaps:
    """Per-pixel constants of one camera over one table: ``table_depth`` is H_c (m) and
    ``vertical`` the height gained per metre of depth less along the pixel's ray."""

    table_depth: np.ndarray
    vertical: np.ndarray


@functools.lru_cache(maxsize=8)
def camera_maps(intrinsics: CameraIntrinsics, pose: Pose, table_z: float) -> CameraMaps:
    """H_c and the vertical factor for every pixel (cached: the camera rarely changes)."""
    w, h = intrinsics.width, intrinsics.height
    uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    pixels = np.stack([uu.ravel(), vv.ravel()], axis=1)
    on_table = pixel_on_plane(pixels, table_z, intrinsics, pose)
    table_depth = project(on_table, intrinsics, pose)[:, 2].reshape(h, w)
    rays_cam = np.stack(
        [(uu - intrinsics.cx) / intrinsics.fx, (vv - intrinsics.cy) / intrinsics.fy, np.ones_like(uu)],
        axis=-1,
    )
    vertical = -(rays_cam @ pose.rotation()[2, :])
    maps = CameraMaps(table_depth.astype(np.float32), vertical.astype(np.float32))
    maps.table_depth.flags.writeable = False
    maps.vertical.flags.writeable = False
    return maps


def height_map(capture: SceneCapture, table_z: float, depth_unit_m: float = 0.001) -> np.ndarray:
    """Eq. (2) at every pixel: height above the table (m), NaN where depth is missing."""
    k = capture.intrinsics
    depth = capture.depth_mm
    if depth.ndim != 2 or depth.shape != (k.height, k.width):
        raise StageError(
            f"scene capture: depth image is {depth.shape}, expected ({k.height}, {k.width}) "
            "like the camera intrinsics"
        )
    if capture.rgb.shape[:2] != depth.shape:
        raise StageError(f"scene capture: RGB {capture.rgb.shape[:2]} and depth {depth.shape} differ in size")
    maps = camera_maps(k, capture.camera_pose, float(table_z))
    d = depth.astype(np.float32) * np.float32(depth_unit_m)
    heights = (maps.table_depth - d) * maps.vertical
    heights[depth == 0] = np.nan
    return fill_edge_holes(heights, rgb=capture.rgb)


_NEIGHBOURS = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


def fill_edge_holes(heights: np.ndarray, min_valid: int = 4, rgb: np.ndarray | None = None) -> np.ndarray:
    """Fill missing pixels that have at least ``min_valid`` valid neighbours of 8 with the
    height of one of those (in place; returns ``heights``): the neighbour nearest in
    colour when ``rgb`` is given (of equally near ones, the lowest), else the upper median.

    Stereo depth drops pixels on both sides of a depth edge. Such a pixel belongs to the
    surface it looks like, so the neighbour of its colour puts it back on its own side
    and faces keep their true outline (the median would bias it to the majority: the
    narrow bays of an E would close). It is always one neighbour's height, never a mean
    of two: a value between a top face and the table would be a surface that does not
    exist (a notch in the top face, a point floating between objects). Wide holes, such
    as the band beside a raised edge that one imager cannot see, have too few valid
    neighbours and stay missing rather than being filled with the wrong surface.
    """
    rows, cols = np.nonzero(np.isnan(heights))
    if len(rows) == 0:
        return heights
    padded = np.pad(heights, 1, constant_values=np.nan)
    neigh = np.stack([padded[rows + 1 + dy, cols + 1 + dx] for dy, dx in _NEIGHBOURS], axis=1)
    valid = np.isfinite(neigh)
    enough = valid.sum(axis=1) >= min_valid
    rows, cols, neigh, valid = rows[enough], cols[enough], neigh[enough], valid[enough]
    if rgb is not None:
        h, w = heights.shape
        own = rgb[rows, cols].astype(np.int16)
        # (neighbours off the image are invalid anyway: clipping only keeps indexes legal)
        diff = np.stack(
            [
                np.abs(rgb[np.clip(rows + dy, 0, h - 1), np.clip(cols + dx, 0, w - 1)] - own).sum(axis=1)
                for dy, dx in _NEIGHBOURS
            ],
            axis=1,
        )
        diff = np.where(valid, diff, np.iinfo(np.int16).max)  # valid ones only
        # of neighbours equally near in colour, the lowest surface: in dim light the colours
        # of a letter E and of the table in its narrow slots are often equal levels, and
        # the first neighbour in order (its top face as often as not) closed the slots
        nearest = diff == diff.min(axis=1, keepdims=True)
        pick = np.argmin(np.where(nearest, neigh, np.inf), axis=1)
        heights[rows, cols] = neigh[np.arange(len(neigh)), pick]
        return heights
    neigh.sort(axis=1)  # NaNs sort to the end: the upper median is the middle valid one
    heights[rows, cols] = neigh[np.arange(len(neigh)), valid.sum(axis=1) // 2]
    return heights


# --------------------------------------------------------------------------- segmentation


@dataclass(frozen=True)
class Region:
    """One object's pixels standing above the table: ``rows``/``cols`` index the image,
    ``heights`` are theirs (m); ``top`` is the height of its top plateau (m)."""

    rows: np.ndarray
    cols: np.ndarray
    heights: np.ndarray
    top: float

    def box(self) -> tuple[int, int, int, int]:
        """Bounding box (x1, y1, x2, y2) of the pixels, exclusive at the far side."""
        return int(self.cols.min()), int(self.rows.min()), int(self.cols.max()) + 1, int(self.rows.max()) + 1


_CROSS = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], np.float32)
_RING = np.array([[1, 1, 1], [1, 0, 1], [1, 1, 1]], np.float32)


def segment(heights: np.ndarray, capture: SceneCapture, table_z: float, settings: Settings) -> list[Region]:
    """Split the pixels above the table into objects by their footprints in a top view."""
    # raised pixels with fewer than two raised neighbours are depth noise (they would bridge
    # objects in the grid); they are dropped here, in the image, where faces are dense
    raised = (heights > settings.min_height).astype(np.uint8)
    neighbours = cv2.filter2D(raised, -1, _RING, borderType=cv2.BORDER_CONSTANT)
    rows, cols = np.nonzero(raised & (neighbours >= 2))
    if len(rows) == 0:
        return []
    # depth from the (hole-filled) heights, so that filled pixels land where they belong
    maps = camera_maps(capture.intrinsics, capture.camera_pose, float(table_z))
    depth = maps.table_depth[rows, cols] - heights[rows, cols] / maps.vertical[rows, cols]
    points = back_project(np.stack([cols, rows], axis=1), depth, capture.intrinsics, capture.camera_pose)
    res = settings.grid_resolution
    origin = points[:, :2].min(axis=0) - 2 * res
    ij = np.floor((points[:, :2] - origin) / res).astype(np.int64)
    nx, ny = int(ij[:, 0].max()) + 3, int(ij[:, 1].max()) + 3
    grid = np.zeros((ny, nx), np.uint8)
    grid[ij[:, 1], ij[:, 0]] = 1
    # Pixels land about one per cell, depth noise jittering them by half a cell: a third of
    # a face's cells get none. A cell between at least three of its four neighbours is
    # face (twice, for pairs of empty cells); a gap between two objects or beside a thin
    # strand has at most two. Then an opening cuts the thin strands (side pixels that
    # bridge objects a few millimetres apart) and a closing smooths what is left.
    for _ in range(2):
        grid |= (cv2.filter2D(grid, -1, _CROSS, borderType=cv2.BORDER_CONSTANT) >= 3).astype(np.uint8)
    opened = cv2.morphologyEx(grid, cv2.MORPH_OPEN, np.ones((2, 2), np.uint8))
    opened = cv2.morphologyEx(opened, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    n, labels, stats, _ = components(opened, 8)
    # what the opening took from a face's edge goes back to the object beside it
    near = cv2.dilate(labels.astype(np.float32), np.ones((5, 5), np.uint8)).astype(labels.dtype)
    labels = np.where((labels == 0) & (grid > 0), near, labels)
    pixel_label = labels[ij[:, 1], ij[:, 0]]
    min_cells = settings.min_area / (res * res)
    order = np.argsort(pixel_label, kind="stable")
    bounds = np.searchsorted(pixel_label[order], np.arange(n + 1))
    # what a pixel spans on the table (m), for the sizes of faces found in the image
    k = capture.intrinsics
    pitch = max(float(capture.camera_pose.position[2]) - table_z, 0.05) / max(k.fx, k.fy)
    regions = []
    for label in range(1, n):
        if stats[label, cv2.CC_STAT_AREA] < min_cells:
            continue
        idx = order[bounds[label] : bounds[label + 1]]
        if len(idx) < 8:
            continue
        regions.extend(_split_faces(rows[idx], cols[idx], heights[rows[idx], cols[idx]], pitch, settings))
    return regions


def _split_faces(
    rows: np.ndarray, cols: np.ndarray, hs: np.ndarray, pitch: float, settings: Settings
) -> list[Region]:
    """One footprint component as one region per top face: an object pushed against a
    taller one (a letter against a container's wall) has no gap to it in the top view,
    but its own flat top face well below the other's. Sides are ramps or terraces, too
    thin or too long at any one height to be an object's face. ``pitch``: what a pixel
    spans on the table (m)."""
    regions = []
    for _ in range(4):  # at most a few objects lean on one another
        top = _top_plateau(hs, settings.top_tolerance)
        low = hs < top - 2 * settings.top_tolerance
        part = _flat_patch(rows, cols, hs, low, pitch, settings)
        if part is None:
            break
        top_part = _top_plateau(hs[part], settings.top_tolerance)
        regions.append(Region(rows[part], cols[part], hs[part], top_part))
        keep = np.ones(len(hs), bool)
        keep[part] = False
        rows, cols, hs = rows[keep], cols[keep], hs[keep]
    for part in _apart_tops(rows, cols, hs, pitch, settings):
        regions.append(
            Region(rows[part], cols[part], hs[part], _top_plateau(hs[part], settings.top_tolerance))
        )
    return regions


def _apart_tops(
    rows: np.ndarray, cols: np.ndarray, hs: np.ndarray, pitch: float, settings: Settings
) -> list[np.ndarray]:
    """The region's pixels by top face: two objects of one height that touch share a
    footprint but not a top face. Each face-sized piece of the top plateau takes the
    pixels nearest to it; one piece (the usual case) takes them all."""
    everything = [np.arange(len(hs))]
    top = _top_plateau(hs, settings.top_tolerance)
    r0, c0 = rows.min(), cols.min()
    mask = np.zeros((rows.max() - r0 + 1, cols.max() - c0 + 1), np.uint8)
    high = hs >= top - settings.top_tolerance
    mask[rows[high] - r0, cols[high] - c0] = 1
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, labels, stats, _ = components(mask, 8)
    faces = [i for i in range(1, n) if _is_face(labels == i, float(stats[i, cv2.CC_STAT_AREA]), pitch)]
    if len(faces) < 2:
        return everything
    dist = np.stack(
        [cv2.distanceTransform((labels != i).astype(np.uint8), cv2.DIST_L2, 3) for i in faces], axis=0
    )
    owner = np.argmin(dist[:, rows - r0, cols - c0], axis=0)
    return [np.flatnonzero(owner == j) for j in range(len(faces))]


def components(mask: np.ndarray, connectivity: int = 8) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """``cv2.connectedComponentsWithStats`` with 16-bit labels, three times faster on a
    full frame than 32-bit ones; 32-bit when a mask has more components than 16 bits
    count (OpenCV refuses to overflow them)."""
    try:
        return cv2.connectedComponentsWithStats(mask, connectivity=connectivity, ltype=cv2.CV_16U)
    except cv2.error:
        return cv2.connectedComponentsWithStats(mask, connectivity=connectivity, ltype=cv2.CV_32S)


def outline_points(mask: np.ndarray) -> np.ndarray | None:
    """(N, 1, 2) int32 points of a mask's outer outlines (None: an empty mask). They have the
    pixels' own convex hull and minimum-area rectangle, from a few dozen points where the
    pixels are thousands (hulls of whole masks were a tenth of a demo frame's detection)."""
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    return np.concatenate(contours) if contours else None


def _is_face(patch: np.ndarray, area: float, pitch: float) -> bool:
    """Whether a patch of pixels (boolean image, ``area`` of them) is the size and shape
    of an object's top face (:data:`_FACE_AREA`, :data:`_FACE_WIDTH`,
    :data:`_FACE_SOLIDITY`)."""
    if area < _FACE_AREA / pitch**2:
        return False
    points = outline_points(patch)
    (_, _), (w, h), _ = cv2.minAreaRect(points)
    hull_area = max(cv2.contourArea(cv2.convexHull(points)), 1.0)
    return (
        min(w, h) * pitch >= _FACE_WIDTH[0]
        and max(w, h) * pitch <= _FACE_WIDTH[1]
        and (area >= _FACE_SOLIDITY * hull_area)
    )


# What an object's top face split off another object's footprint must be like: the
# catalogue's dragged objects are 30-40 mm across and fill half their hull or more; a
# terrace of a wall's side is a strip, straight or bent round a corner.
_FACE_AREA = 150e-6  # m^2, at least
_FACE_WIDTH = (0.015, 0.06)  # m, the narrow and the long side of its rectangle
_FACE_SOLIDITY = 0.4  # its area over its hull's, at least (a letter's is about 0.7)
_FACE_HIGHER_EDGE = 0.3  # of the ground round it higher than it, at most (a step: about 0.4)


def _flat_patch(
    rows: np.ndarray, cols: np.ndarray, hs: np.ndarray, low: np.ndarray, pitch: float, settings: Settings
) -> np.ndarray | None:
    """Which pixels of a region form the largest flat patch around the most common height
    of its ``low`` pixels that is an object's face, with the pixels next to it (its
    edges); None when there is none. Indexes into the inputs.

    A face is an object's size and shape, and the top of something: what lies round it
    is lower, but where it touches the taller object. A step of a side (a terrace of a
    rendered wall, the middle of a drawn prism's side) has higher ground along half its
    edge.
    """
    if low.sum() < _FACE_AREA / pitch**2:
        return None
    tol = settings.top_tolerance
    bins = np.floor(hs[low] / tol).astype(np.int64)
    values, counts = np.unique(bins, return_counts=True)
    mode = (values[np.argmax(counts)] + 0.5) * tol
    near = low & (np.abs(hs - mode) <= tol)
    r0, c0 = rows.min() - 6, cols.min() - 6  # room for the ring round a face at the edge
    shape = (rows.max() - r0 + 7, cols.max() - c0 + 7)
    mask = np.zeros(shape, np.uint8)
    mask[rows[near] - r0, cols[near] - c0] = 1
    # a 5x5 opening removes strips of a side's ramp that happen to lie at this height
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5)))
    n, labels, stats, _ = components(mask, 8)
    if n < 2:
        return None
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    patch = (labels == best).astype(np.uint8)
    if not _is_face(patch > 0, float(stats[best, cv2.CC_STAT_AREA]), pitch):
        return None
    grown = cv2.dilate(patch, np.ones((5, 5), np.uint8))
    heights = np.full(shape, np.nan, np.float32)
    heights[rows - r0, cols - c0] = hs
    # the ground round it: pixels of the region, or lower ones that are not (the floor)
    ring = (cv2.dilate(grown, np.ones((5, 5), np.uint8)) > 0) & (grown == 0)
    if float(np.mean(np.nan_to_num(heights[ring], nan=0.0) > mode + tol)) > _FACE_HIGHER_EDGE:
        return None
    return np.flatnonzero(grown[rows - r0, cols - c0] > 0)


def _top_plateau(hs: np.ndarray, tolerance: float) -> float:
    # The top face is most of an object's pixels, its sides the rest (more of them far
    # from the image centre): the 90th percentile lies on the top face, and the top is
    # the median of the pixels near it.
    high = float(np.percentile(hs, 90))
    return float(np.median(hs[hs >= high - tolerance]))


# --------------------------------------------------------------------------- measuring


@dataclass(frozen=True)
class Measurement:
    """Everything geometric about one object.

    ``position`` is the centre of the top face in the base frame (the centroid of its
    convex hull, which is where the catalogue centres every outline); ``height`` is eq. (2)
    taken robustly over the top face; ``outline`` the top face's convex hull in base xy (m);
    ``shape_mask`` the top face rasterised at ``shape_resolution`` (rows +y, columns +x);
    ``brightness`` the top face's grey level over the table's.
    """

    position: tuple[float, float, float]
    height: float
    size: tuple[float, float]
    yaw: float
    box: tuple[float, float, float, float]
    pixel_centre: tuple[float, float]
    outline: np.ndarray
    shape_mask: np.ndarray
    shape_resolution: float
    brightness: float


def table_grey(capture: SceneCapture, heights: np.ndarray) -> float:
    """The median grey level of the bare table (pixels within 2 mm of it), sampled."""
    grey = cv2.cvtColor(capture.rgb, cv2.COLOR_RGB2GRAY)
    sample = (slice(None, None, 4), slice(None, None, 4))
    flat = np.abs(heights[sample]) < 0.002
    values = grey[sample][flat]
    return float(np.median(values)) if len(values) else float(np.median(grey))


def measure(
    region: Region,
    capture: SceneCapture,
    heights: np.ndarray,
    table_z: float,
    table_level: float,
    settings: Settings,
) -> Measurement | None:
    """Measure one region; ``None`` when its top face is too small to tell anything."""
    k, pose = capture.intrinsics, capture.camera_pose
    top_pixels = region.heights >= region.top - settings.top_tolerance
    x1, y1, x2, y2 = region.box()
    pad = 3
    x1, y1 = max(x1 - pad, 0), max(y1 - pad, 0)
    x2, y2 = min(x2 + pad, k.width), min(y2 + pad, k.height)
    mask = np.zeros((y2 - y1, x2 - x1), np.uint8)
    mask[region.rows[top_pixels] - y1, region.cols[top_pixels] - x1] = 255
    # depth holes (0) inside the top face are single pixels or short runs at its edge
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    if cv2.countNonZero(mask) < 8:
        return None
    height = robust_height(mask, heights[y1:y2, x1:x2])
    if not math.isfinite(height):
        height = region.top
    plane_z = table_z + height
    shape_mask, origin, res = _to_plane(mask, (x1, y1), plane_z, k, pose, settings.shape_resolution)
    contours, _ = cv2.findContours(shape_mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    points = np.vstack([c.reshape(-1, 2) for c in contours]).astype(float)
    hull = cv2.convexHull(points.astype(np.float32)).reshape(-1, 2).astype(float) * res + origin
    cx, cy = polygon_centroid(hull)
    size, yaw = footprint(hull)
    position = (cx, cy, plane_z)
    # the box of what the camera sees of the object, sides included (as labels are drawn)
    box = tuple(float(v) for v in region.box())
    uvz = project(np.array([position]), k, pose)[0]
    grey = cv2.cvtColor(capture.rgb[y1:y2, x1:x2], cv2.COLOR_RGB2GRAY)
    inner = cv2.erode(mask, np.ones((3, 3), np.uint8))
    values = grey[inner > 0] if cv2.countNonZero(inner) else grey[mask > 0]
    brightness = float(np.median(values)) / max(table_level, 1.0)
    return Measurement(
        position=position,
        height=height,
        size=size,
        yaw=yaw,
        box=box,  # type: ignore[arg-type]
        pixel_centre=(float(uvz[0]), float(uvz[1])),
        outline=hull,
        shape_mask=shape_mask,
        shape_resolution=res,
        brightness=brightness,
    )


def robust_height(mask: np.ndarray, heights: np.ndarray) -> float:
    """Eq. (2)'s H_o over a face: the median of the valid heights of its inner pixels
    (the mask eroded away from the edges, where depth mixes faces), outliers beyond
    three median absolute deviations dropped."""
    inner = cv2.erode(mask, np.ones((5, 5), np.uint8))
    if cv2.countNonZero(inner) < 5:
        inner = mask
    values = heights[inner > 0]
    values = values[np.isfinite(values)]
    if len(values) == 0:
        return float("nan")
    median = float(np.median(values))
    mad = float(np.median(np.abs(values - median))) * 1.4826
    kept = values[np.abs(values - median) <= 3 * max(mad, 1e-4)]
    return float(np.median(kept)) if len(kept) else median


def _to_plane(
    mask: np.ndarray,
    offset: tuple[int, int],
    plane_z: float,
    k: CameraIntrinsics,
    pose: Pose,
    res: float,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Warp an image mask of a horizontal face onto its plane: a metric grid of ``res``.

    Returns the grid mask, the base xy of its cell (0, 0) and the resolution.
    """
    h, w = mask.shape
    x0, y0 = offset
    corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], dtype=float)
    xy = pixel_on_plane(corners + np.array([x0, y0]), plane_z, k, pose)[:, :2]
    origin = xy.min(axis=0) - 2 * res
    size = np.ceil((xy.max(axis=0) - origin) / res).astype(int) + 3
    dst = (xy - origin) / res
    homography = cv2.getPerspectiveTransform(corners.astype(np.float32), dst.astype(np.float32))
    warped = cv2.warpPerspective(mask, homography, (int(size[0]), int(size[1])), flags=cv2.INTER_LINEAR)
    return (warped > 127).astype(np.uint8) * 255, origin, res


def polygon_centroid(polygon: np.ndarray) -> tuple[float, float]:
    """Area centroid of a simple polygon (N, 2) by the shoelace formula."""
    x, y = polygon[:, 0], polygon[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    area = cross.sum() / 2
    if abs(area) < 1e-12:
        return float(x.mean()), float(y.mean())
    return float(((x + xn) * cross).sum() / (6 * area)), float(((y + yn) * cross).sum() / (6 * area))


def footprint(hull: np.ndarray) -> tuple[tuple[float, float], float]:
    """(length, width) of the minimum-area rectangle about ``hull`` and the yaw of its long
    side in (-pi/2, pi/2]."""
    (_, _), (a, b), _ = cv2.minAreaRect((hull * 1000.0).astype(np.float32))
    corners = cv2.boxPoints(cv2.minAreaRect((hull * 1000.0).astype(np.float32))) / 1000.0
    edges = [corners[1] - corners[0], corners[2] - corners[1]]
    long_edge = max(edges, key=lambda e: float(np.hypot(*e)))
    yaw = math.atan2(float(long_edge[1]), float(long_edge[0]))
    if yaw <= -math.pi / 2:
        yaw += math.pi
    elif yaw > math.pi / 2:
        yaw -= math.pi
    return (max(a, b) / 1000.0, min(a, b) / 1000.0), yaw


def crop(rgb: np.ndarray, box: tuple[float, float, float, float], margin: float) -> np.ndarray:
    """The RGB patch around ``box`` with ``margin`` of its size added on each side (a copy)."""
    h, w = rgb.shape[:2]
    x1, y1, x2, y2 = box
    mx, my = (x2 - x1) * margin + 2, (y2 - y1) * margin + 2
    a, b = int(max(math.floor(x1 - mx), 0)), int(max(math.floor(y1 - my), 0))
    c, d = int(min(math.ceil(x2 + mx), w)), int(min(math.ceil(y2 + my), h))
    return rgb[b:d, a:c].copy()


def detected_object(
    m: Measurement,
    class_name: str,
    category: Category,
    score: float,
    capture: SceneCapture,
    table_z: float,
    settings: Settings,
    box: tuple[float, float, float, float] | None = None,
) -> DetectedObject:
    """A :class:`DetectedObject` from a measurement; base objects get height 0 (paper
    3.2), their position on the table plane."""
    box = box or m.box
    if category == Category.BASE:
        height, position = 0.0, (m.position[0], m.position[1], table_z)
    else:
        height, position = m.height, m.position
    return DetectedObject(
        class_name=class_name,
        category=category,
        score=float(score),
        box=tuple(float(v) for v in box),  # type: ignore[arg-type]
        pixel_centre=m.pixel_centre,
        position=tuple(float(v) for v in position),  # type: ignore[arg-type]
        height=float(height),
        size=(float(m.size[0]), float(m.size[1])),
        yaw=float(m.yaw),
        crop=crop(capture.rgb, box, settings.crop_margin),
    )
