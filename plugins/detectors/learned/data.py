"""YOLO-format detection datasets and their augmentation.

A dataset is described by a ``data.yaml`` (``path``, ``train``, ``val``, ``names``) as
Ultralytics and most labelling tools write it: images under ``path/train``, one label file
per image under the same path with ``images`` replaced by ``labels`` and the suffix
``.txt``, one ``class xc yc w h`` line (normalised to the image) per object.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from .paste import paste as paste_pieces

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")


class DatasetError(Exception):
    """A dataset file is missing or malformed; the message names the file and line."""


@dataclass(frozen=True)
class DatasetSpec:
    root: Path
    train: Path
    val: Path
    names: tuple[str, ...]


def read_spec(data_yaml: Path) -> DatasetSpec:
    """Read a data.yaml; relative ``path`` is taken from the yaml's own folder."""
    data_yaml = Path(data_yaml)
    try:
        data = yaml.safe_load(data_yaml.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise DatasetError(f"{data_yaml}: cannot be read as YAML: {exc}") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{data_yaml}: expected a mapping with path, train, val, names")
    for key in ("train", "val", "names"):
        if key not in data:
            raise DatasetError(f"{data_yaml}: {key}: missing; a YOLO data.yaml needs train, val and names")
    root = Path(data.get("path") or data_yaml.parent)
    if not root.is_absolute():
        root = data_yaml.parent / root
    names = data["names"]
    if isinstance(names, dict):
        names = [names[k] for k in sorted(names)]
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise DatasetError(f"{data_yaml}: names: expected a list or an index -> name mapping of strings")
    return DatasetSpec(root, root / data["train"], root / data["val"], tuple(names))


def image_files(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise DatasetError(f"{folder}: no such image folder")
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


def label_file(image: Path) -> Path:
    parts = list(image.parts)
    idx = len(parts) - 1 - parts[::-1].index("images") if "images" in parts else None
    if idx is None:
        return image.with_suffix(".txt")
    parts[idx] = "labels"
    return Path(*parts).with_suffix(".txt")


def read_labels(path: Path, num_classes: int) -> np.ndarray:
    """(N, 5) rows of class, xc, yc, w, h (normalised); none when the file is absent."""
    if not path.is_file():
        return np.zeros((0, 5), np.float32)
    rows = []
    for i, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        fields = line.split()
        try:
            values = [float(v) for v in fields]
        except ValueError:
            raise DatasetError(f"{path}:{i}: expected 'class xc yc w h' numbers, got {line!r}") from None
        if len(values) != 5 or not values[0].is_integer() or not 0 <= values[0] < num_classes:
            raise DatasetError(f"{path}:{i}: expected 'class xc yc w h' with class in 0..{num_classes - 1}")
        rows.append(values)
    return np.array(rows, np.float32).reshape(-1, 5)


def letterbox(image: np.ndarray, size: int, multiple: int | None = None) -> tuple[np.ndarray, float]:
    """Resize to fit ``size`` x ``size`` (padding right and bottom); returns the scale.

    With ``multiple``, the padding only rounds each side up to a multiple of it (the
    network is fully convolutional: a 640x480 camera image needs no 640x640 input, and
    the rows of padding would cost a quarter of the inference).
    """
    h, w = image.shape[:2]
    scale = size / max(h, w)
    resized = cv2.resize(image, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_AREA)
    rows, cols = (size, size)
    if multiple is not None:
        rows, cols = (-(-n // multiple) * multiple for n in resized.shape[:2])
    out = np.full((rows, cols, 3), 114, np.uint8)
    out[: resized.shape[0], : resized.shape[1]] = resized
    return out, scale


@dataclass
class Sample:
    """One image at the network's size (RGB) and its boxes (N, 5): class, x1, y1, x2, y2 px."""

    image: np.ndarray
    boxes: np.ndarray
    name: str


def read_labelled(path: Path, num_classes: int) -> tuple[np.ndarray, np.ndarray]:
    """An image (RGB, full size) and its boxes (N, 5): class, x1, y1, x2, y2 in pixels."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DatasetError(f"{path}: not a readable image")
    h, w = bgr.shape[:2]
    labels = read_labels(label_file(path), num_classes)
    boxes = np.zeros((len(labels), 5), np.float32)
    boxes[:, 0] = labels[:, 0]
    boxes[:, 1] = (labels[:, 1] - labels[:, 3] / 2) * w
    boxes[:, 2] = (labels[:, 2] - labels[:, 4] / 2) * h
    boxes[:, 3] = (labels[:, 1] + labels[:, 3] / 2) * w
    boxes[:, 4] = (labels[:, 2] + labels[:, 4] / 2) * h
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), boxes


def load_split(folder: Path, names: tuple[str, ...], size: int, limit: int | None = None) -> list[Sample]:
    """Every image of a split (the first ``limit`` in name order), resized, with its boxes."""
    files = image_files(folder)[:limit] if limit else image_files(folder)
    samples = []
    for path in files:
        rgb, boxes = read_labelled(path, len(names))
        image, scale = letterbox(rgb, size)
        boxes[:, 1:] *= scale
        samples.append(Sample(image, boxes, path.stem))
    return samples


def augment(
    sample: Sample,
    rng: np.random.Generator,
    crop: int | None = None,
    bank: list | None = None,
    paste: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """A random view of a sample: flips, quarter turns, small scale and shift, a random
    ``crop`` x ``crop`` window, objects of other images pasted onto its free table (up to
    ``paste`` pieces of ``bank``, see ``paste.py``; four views in five), brightness/HSV
    (dim light) last (the network is fully convolutional, so training on windows costs less
    and sees the same objects). Returns the image and its boxes (class, x1, y1, x2, y2);
    objects cut to less than 60 % of their area by the window are dropped."""
    image, boxes = sample.image.copy(), sample.boxes.copy()
    size = image.shape[0]
    if rng.random() < 0.5:
        image = image[:, ::-1]
        boxes[:, [1, 3]] = size - boxes[:, [3, 1]]
    if rng.random() < 0.5:
        image = image[::-1]
        boxes[:, [2, 4]] = size - boxes[:, [4, 2]]
    turns = int(rng.integers(4))
    for _ in range(turns):  # 90 degrees counter-clockwise: (x, y) -> (y, size - x)
        image = np.rot90(image)
        x1, y1, x2, y2 = boxes[:, 1].copy(), boxes[:, 2].copy(), boxes[:, 3].copy(), boxes[:, 4].copy()
        boxes[:, 1], boxes[:, 2], boxes[:, 3], boxes[:, 4] = y1, size - x2, y2, size - x1
    scale = float(rng.uniform(0.85, 1.15))
    tx, ty = (rng.uniform(-0.08, 0.08, size=2) * size).tolist()
    matrix = np.array([[scale, 0, (1 - scale) * size / 2 + tx], [0, scale, (1 - scale) * size / 2 + ty]])
    image = cv2.warpAffine(np.ascontiguousarray(image), matrix, (size, size), borderValue=(114, 114, 114))
    boxes[:, [1, 3]] = boxes[:, [1, 3]] * scale + matrix[0, 2]
    boxes[:, [2, 4]] = boxes[:, [2, 4]] * scale + matrix[1, 2]
    boxes[:, 1:] = np.clip(boxes[:, 1:], 0, size)
    full = (boxes[:, 3] - boxes[:, 1]) * (boxes[:, 4] - boxes[:, 2])
    if crop and crop < size:
        x0, y0 = (int(v) for v in rng.integers(0, size - crop + 1, size=2))
        image = image[y0 : y0 + crop, x0 : x0 + crop]
        boxes[:, [1, 3]] = np.clip(boxes[:, [1, 3]] - x0, 0, crop)
        boxes[:, [2, 4]] = np.clip(boxes[:, [2, 4]] - y0, 0, crop)
    area = (boxes[:, 3] - boxes[:, 1]) * (boxes[:, 4] - boxes[:, 2])
    kept = boxes[(area > 16) & (area >= 0.6 * full)]
    if bank and paste > 0 and rng.random() < 0.8:
        # into the window itself, so every pasted object is seen; clear of every object
        # still visible in it (also those cut too much to be labelled)
        count = int(rng.integers(1, paste + 1))
        image, pasted = paste_pieces(np.ascontiguousarray(image), boxes[area > 0], bank, rng, count)
        kept = np.concatenate([kept, pasted])
    # colour last, on the window only: per-pixel, so the same as on the whole image, cheaper
    return recoloured(np.ascontiguousarray(image), rng), kept


def recoloured(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The image with random brightness, saturation, hue and sensor noise (shared by the
    detector's and the refiner's training)."""
    # dim rooms are the hard case: gains reach well below 1, with warm or cool casts
    gain_v = math.exp(rng.uniform(math.log(0.3), math.log(1.3)))
    gain_s = rng.uniform(0.6, 1.4)
    shift_h = rng.uniform(-4, 4)
    hsv = cv2.cvtColor(image, cv2.COLOR_RGB2HSV).astype(np.float32)
    hsv[..., 0] = (hsv[..., 0] + shift_h) % 180
    hsv[..., 1] = np.clip(hsv[..., 1] * gain_s, 0, 255)
    hsv[..., 2] = np.clip(hsv[..., 2] * gain_v, 0, 255)
    out = cv2.cvtColor(hsv.astype(np.uint8), cv2.COLOR_HSV2RGB).astype(np.float32)
    out += rng.normal(0, rng.uniform(0, 4), out.shape).astype(np.float32)
    return np.clip(out, 0, 255).astype(np.uint8)
