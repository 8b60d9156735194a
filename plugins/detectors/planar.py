"""Objects from image masks alone, when there is no depth: prisms on a known plane.

A prism of height ``h`` standing on the plane ``z = z0`` is seen by the camera as the
union of its horizontal slices, each the image of its footprint on the plane of that
slice. Along every image line through the vertical vanishing point (for the top-down
camera, the principal point), the slices are nested intervals sliding outwards with
height, so the top face is exactly the part of the mask that the lifting map (image of
``z0`` to image of ``z0 + h``) also covers: ``top = M & lift(M)``. That removes the
visible sides without needing to tell them apart by colour. Where the sides do differ
in brightness (lit top, shaded sides), the bright part of the mask is the top as well.

The top face then maps to its plane by a homography, as in :mod:`.geometry`, which gives
its outline in metres, its centre and the mask the shape classifier reads.
"""

from __future__ import annotations

import cv2
import numpy as np

from mlmd.camera import pixel_on_plane, project
from mlmd.model import SceneCapture

from .geometry import Measurement, _to_plane, components, footprint, polygon_centroid


def lift_homography(
    offset: tuple[int, int], size: tuple[int, int], z0: float, h: float, capture: SceneCapture
) -> np.ndarray:
    """The homography, in a crop's pixels, from the image of plane ``z0`` to that of ``z0 + h``."""
    k, pose = capture.intrinsics, capture.camera_pose
    x0, y0 = offset
    w, hh = size
    corners = np.array([[0, 0], [w - 1, 0], [w - 1, hh - 1], [0, hh - 1]], dtype=float)
    on_plane = pixel_on_plane(corners + np.array([x0, y0]), z0, k, pose)
    on_plane[:, 2] += h
    lifted = project(on_plane, k, pose)[:, :2] - np.array([x0, y0])
    return cv2.getPerspectiveTransform(corners.astype(np.float32), lifted.astype(np.float32))


def swept_top(
    mask: np.ndarray, offset: tuple[int, int], z0: float, h: float, capture: SceneCapture
) -> np.ndarray:
    """The top face of a prism of height ``h`` on ``z0`` from its whole silhouette ``mask``."""
    pad = 16  # the lifted mask moves outwards: room for it in the crop
    big = np.pad(mask, pad)
    off = (offset[0] - pad, offset[1] - pad)
    homography = lift_homography(off, (big.shape[1], big.shape[0]), z0, h, capture)
    lifted = cv2.warpPerspective(big, homography, (big.shape[1], big.shape[0]), flags=cv2.INTER_NEAREST)
    top = cv2.bitwise_and(big, lifted)[pad:-pad, pad:-pad]
    return top


def bright_top(mask: np.ndarray, crop: np.ndarray, fraction: float = 0.78) -> np.ndarray:
    """The lit top face of a coloured object: its mask's pixels at least ``fraction`` as
    bright (channel sum) as the mask's bright part (the shaded sides are about half)."""
    intensity = crop.sum(axis=2)
    values = intensity[mask > 0]
    if len(values) == 0:
        return mask
    reference = float(np.percentile(values, 75))
    top = ((intensity >= fraction * reference) & (mask > 0)).astype(np.uint8) * 255
    top = cv2.morphologyEx(top, cv2.MORPH_OPEN, np.ones((2, 2), np.uint8))
    # keep the largest piece: stray bright pixels on a side are not the top
    n, labels, stats, _ = components(top, 8)
    if n < 2:
        return mask
    best = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return (labels == best).astype(np.uint8) * 255


def measure_flat(
    top: np.ndarray,
    offset: tuple[int, int],
    plane_z: float,
    height: float,
    capture: SceneCapture,
    table_grey: float,
    box: tuple[float, float, float, float],
    shape_resolution: float,
) -> Measurement | None:
    """Measure a top face known to lie on ``plane_z``; ``None`` when it is too small."""
    if cv2.countNonZero(top) < 8:
        return None
    k, pose = capture.intrinsics, capture.camera_pose
    shape_mask, origin, res = _to_plane(top, offset, plane_z, k, pose, shape_resolution)
    contours, _ = cv2.findContours(shape_mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    points = np.vstack([c.reshape(-1, 2) for c in contours]).astype(np.float32)
    hull = cv2.convexHull(points).reshape(-1, 2).astype(float) * res + origin
    cx, cy = polygon_centroid(hull)
    size, yaw = footprint(hull)
    position = (cx, cy, plane_z)
    uvz = project(np.array([position]), k, pose)[0]
    x0, y0 = offset
    th, tw = top.shape
    grey = cv2.cvtColor(capture.rgb[y0 : y0 + th, x0 : x0 + tw], cv2.COLOR_RGB2GRAY)
    inner = cv2.erode(top, np.ones((3, 3), np.uint8))
    values = grey[inner > 0] if cv2.countNonZero(inner) else grey[top > 0]
    return Measurement(
        position=position,
        height=height,
        size=size,
        yaw=yaw,
        box=box,
        pixel_centre=(float(uvz[0]), float(uvz[1])),
        outline=hull,
        shape_mask=shape_mask,
        shape_resolution=res,
        brightness=float(np.median(values)) / max(table_grey, 1.0),
    )
