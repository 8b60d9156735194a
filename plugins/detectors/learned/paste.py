"""Copy-paste augmentation: labelled objects cut from the training images and pasted,
turned, rescaled and recoloured, onto free table of other images, so that a few images
give many layouts.

A piece is one object (or a container with the objects lying in it: pasting a container
alone would bring its contents unlabelled), cut with a mask of the pixels that differ
from the table around it (no depth needed, so any YOLO dataset works). Its colours are
scaled to the table it lands on (a bright-room object pasted into a dim room is dimmed).
Single objects may turn by any angle (their box is measured again on the turned mask);
groups turn by quarter turns and flips only, where boxes stay exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

MARGIN = 4  # px of table ring around a box, for the table colour
CONTAINED = 0.7  # a box this much inside another belongs to the other's piece


@dataclass
class Piece:
    """A patch (RGB), its alpha mask (0..1) and boxes (class, x1, y1, x2, y2 in patch px)."""

    image: np.ndarray
    mask: np.ndarray
    boxes: np.ndarray
    table: np.ndarray  # median table colour (3,) around it
    rotatable: bool  # one object: any angle; a group: quarter turns only


def _inside(a: np.ndarray, b: np.ndarray) -> float:
    """Fraction of box a's area inside box b (x1, y1, x2, y2)."""
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    area = max((a[2] - a[0]) * (a[3] - a[1]), 1e-6)
    return w * h / area


def object_mask(patch: np.ndarray, box: tuple[int, int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of ``patch`` inside ``box`` (x1, y1, x2, y2 in patch px, at least MARGIN from
    its edges) that differ from the table ring around the box; holes filled. Returns the
    mask (uint8 0/1) and the table colour. A mask that finds too little is the whole box."""
    x1, y1, x2, y2 = box
    ring = np.ones(patch.shape[:2], bool)
    ring[y1:y2, x1:x2] = False
    ring[: max(y1 - MARGIN, 0)] = False
    ring[y2 + MARGIN :] = False
    ring[:, : max(x1 - MARGIN, 0)] = False
    ring[:, x2 + MARGIN :] = False
    pixels = patch[ring].astype(np.float32)
    table = np.median(pixels, axis=0) if len(pixels) else np.full(3, 114.0, np.float32)
    spread = float(np.median(np.abs(pixels - table).max(-1))) if len(pixels) else 0.0
    diff = np.abs(patch.astype(np.float32) - table).max(-1)
    mask = np.zeros(patch.shape[:2], np.uint8)
    mask[y1:y2, x1:x2] = diff[y1:y2, x1:x2] > max(10.0, 4.0 * spread)
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    # fill holes: whatever the outside flood does not reach is inside the object
    flood = np.pad(mask, 1).copy()
    cv2.floodFill(flood, None, (0, 0), 1)
    mask = mask | (1 - flood[1:-1, 1:-1])
    if mask.sum() < 0.2 * max((x2 - x1) * (y2 - y1), 1):
        mask[:] = 0
        mask[y1:y2, x1:x2] = 1
    return mask, table


def pieces_of(image: np.ndarray, boxes: np.ndarray) -> list[Piece]:
    """The pieces of one training image (boxes: class, x1, y1, x2, y2 px). Objects cut by
    the image's edge are left out."""
    size_y, size_x = image.shape[:2]
    n = len(boxes)
    owner = list(range(n))
    for i in range(n):
        for j in range(n):
            if i == j:
                continue
            area_i = (boxes[i, 3] - boxes[i, 1]) * (boxes[i, 4] - boxes[i, 2])
            area_j = (boxes[j, 3] - boxes[j, 1]) * (boxes[j, 4] - boxes[j, 2])
            if area_j > area_i and _inside(boxes[i, 1:], boxes[j, 1:]) >= CONTAINED:
                owner[i] = j
    # follow chains (an object in a container in another container) to the outermost
    for i in range(n):
        seen = 0
        while owner[owner[i]] != owner[i] and seen < n:
            owner[i], seen = owner[owner[i]], seen + 1
    out = []
    for root in sorted(set(owner)):
        members = boxes[[i for i in range(n) if owner[i] == root]]
        x1, y1 = members[:, 1].min(), members[:, 2].min()
        x2, y2 = members[:, 3].max(), members[:, 4].max()
        if x1 < 2 or y1 < 2 or x2 > size_x - 2 or y2 > size_y - 2 or x2 - x1 < 4 or y2 - y1 < 4:
            continue
        single = len(members) == 1
        pad = MARGIN + (math.ceil(0.25 * max(x2 - x1, y2 - y1)) if single else 0)
        ix1, iy1 = max(int(x1) - pad, 0), max(int(y1) - pad, 0)
        ix2, iy2 = min(math.ceil(x2) + pad, size_x), min(math.ceil(y2) + pad, size_y)
        patch = image[iy1:iy2, ix1:ix2]
        inner = (int(x1) - ix1, int(y1) - iy1, math.ceil(x2) - ix1, math.ceil(y2) - iy1)
        mask, table = object_mask(patch, inner)
        local = members.copy()
        local[:, [1, 3]] -= ix1
        local[:, [2, 4]] -= iy1
        out.append(Piece(patch.copy(), mask.astype(np.float32), local, table, single))
    return out


def _turn(piece: Piece, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A random flip/quarter-turn (any angle and a small rescale for single objects)."""
    image, mask, boxes = piece.image, piece.mask, piece.boxes.copy()
    h, w = mask.shape
    if rng.random() < 0.5:
        image, mask = image[:, ::-1], mask[:, ::-1]
        boxes[:, [1, 3]] = w - boxes[:, [3, 1]]
    for _ in range(int(rng.integers(4))):
        h, w = mask.shape
        image, mask = np.rot90(image), np.rot90(mask)
        x1, y1, x2, y2 = boxes[:, 1].copy(), boxes[:, 2].copy(), boxes[:, 3].copy(), boxes[:, 4].copy()
        boxes[:, 1], boxes[:, 2], boxes[:, 3], boxes[:, 4] = y1, w - x2, y2, w - x1
    image, mask = np.ascontiguousarray(image), np.ascontiguousarray(mask)
    if not piece.rotatable:
        return image, mask, boxes
    angle = float(rng.uniform(-180, 180))
    scale = float(rng.uniform(0.9, 1.1))
    h, w = mask.shape
    m = cv2.getRotationMatrix2D((w / 2, h / 2), angle, scale)
    # the label box's margins around the object's mask are kept on the turned mask
    b = boxes[0, 1:]
    ys, xs = np.nonzero(mask > 0.5)
    if len(xs) == 0:
        return image, mask, boxes
    margins = np.array([xs.min() - b[0], ys.min() - b[1], b[2] - xs.max() - 1, b[3] - ys.max() - 1])
    turned = cv2.warpAffine(mask, m, (w, h), flags=cv2.INTER_LINEAR)
    ys, xs = np.nonzero(turned > 0.5)
    if len(xs) == 0 or xs.min() == 0 or ys.min() == 0 or xs.max() == w - 1 or ys.max() == h - 1:
        return image, mask, boxes  # turned out of its patch: keep it unturned
    image = cv2.warpAffine(image, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    margin = float(np.mean(margins)) * scale
    box = np.array([xs.min() - margin, ys.min() - margin, xs.max() + 1 + margin, ys.max() + 1 + margin])
    boxes = boxes.copy()
    boxes[0, 1:] = box
    return image, turned, boxes


def _recolour(image: np.ndarray, mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Turn the hue of the masked pixels (object colours are no cue to the class)."""
    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV)
    shift = int(rng.integers(0, 180))
    hue = (hsv[..., 0].astype(np.int32) + shift) % 180
    hsv[..., 0] = np.where(mask > 0.5, hue, hsv[..., 0]).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def paste(
    image: np.ndarray,
    obstacles: np.ndarray,
    bank: list[Piece],
    rng: np.random.Generator,
    count: int,
    border: int = 8,
    tries: int = 20,
) -> tuple[np.ndarray, np.ndarray]:
    """Paste up to ``count`` random pieces of ``bank`` onto ``image`` where they overlap no
    box of ``obstacles`` (class, x1, y1, x2, y2) and no other pasted piece; returns the
    new image and the pasted boxes (class, x1, y1, x2, y2)."""
    out = [np.zeros((0, 5), np.float32)]
    if not bank or count <= 0:
        return image, out[0]
    image = image.astype(np.float32)
    size_y, size_x = image.shape[:2]
    taken = [b[1:] + np.array([-4, -4, 4, 4]) for b in obstacles]
    for _ in range(count):
        piece = bank[int(rng.integers(len(bank)))]
        patch, mask, local = _turn(piece, rng)
        if rng.random() < 0.5:
            patch = _recolour(patch, mask, rng)
        h, w = mask.shape
        if w + 2 * border >= size_x or h + 2 * border >= size_y:
            continue
        ys, xs = np.nonzero(mask > 0.5)
        if len(xs) == 0:
            continue
        # the object's own extent in the patch (what must not overlap other objects)
        lo = np.minimum([xs.min(), ys.min()], local[:, 1:3].min(0))
        ext = np.concatenate([lo, np.maximum([xs.max() + 1, ys.max() + 1], local[:, 3:5].max(0))])
        for _ in range(tries):
            x0 = int(rng.integers(border, size_x - border - w + 1))
            y0 = int(rng.integers(border, size_y - border - h + 1))
            place = ext + np.array([x0, y0, x0, y0])
            if all(_inside(place, t) == 0.0 for t in taken):
                break
        else:
            continue
        region = image[y0 : y0 + h, x0 : x0 + w]
        # colours scaled from the piece's table to the table it lands on
        ring = mask < 0.5
        target = np.median(region[ring], axis=0) if ring.any() else piece.table
        # one gain for all channels: brightness follows the room, the hue stays the object's
        gain = float(np.clip((target.mean() + 1.0) / (piece.table.mean() + 1.0), 0.2, 5.0))
        alpha = cv2.GaussianBlur(mask.astype(np.float32), (3, 3), 0)[..., None]
        region[:] = alpha * np.clip(patch.astype(np.float32) * gain, 0, 255) + (1 - alpha) * region
        placed = local.copy()
        placed[:, [1, 3]] += x0
        placed[:, [2, 4]] += y0
        out.append(placed)
        taken.append(place + np.array([-4, -4, 4, 4]))
    return np.clip(image, 0, 255).astype(np.uint8), np.concatenate(out).astype(np.float32)
