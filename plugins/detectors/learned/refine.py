"""A second look at every box: a small classifier on the box's own pixels.

The detector classifies at stride 8, where a 25 px hexagon spans three cells. On the
seed-4242 bench set most of its errors (about 40 of 50) were hexagon taken for pentagon
and back, and one letter for another, each box found in the right place. The refiner
sees every box again, cut from the camera image as a square window around it scaled to
:data:`CROP` pixels, with the box's size in pixels beside it (a container and a part
look alike at one scale), and says its class or *background*. In training the windows
are turned to any angle (objects lie on the table at any angle; they are never seen
mirrored, so no flips), shifted and scaled a little as a detector's boxes are, and
darkened and recoloured as in dim rooms; background windows are cut from the free table
and from beside the objects.

Its answer replaces the detector's class; the score is the geometric mean of the
detector's score and the refiner's probability of that class, so a box the refiner
calls background falls below the threshold. Boxes that became the same class at one
place are then merged by non-maximum suppression.
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn

from mlmd.config import CellConfig, load_cell_config
from mlmd.model import SceneCapture

from ..geometry import height_map
from ..metrics import iou_matrix
from .data import DatasetError, image_files, read_labelled, read_spec, recoloured
from .model import ConvBN, fused

#: window side in network pixels
CROP = 48
#: the window is this much larger than the box's longer side (the object's outline and
#: some table around it)
MARGIN = 1.3
#: box sizes are given to the network relative to this many pixels
SIZE_UNIT = 32.0
#: heights above the table (eq. 2) are given to the network in units of this many metres
HEIGHT_UNIT_M = 0.05
#: in training, this share of the views have no depth (a demo frame, a dataset without it)
NO_DEPTH = 0.25


class Refiner(nn.Module):
    """CROP x CROP windows (RGB and height above the table) and their boxes' sizes to
    class logits, background last."""

    def __init__(self, num_classes: int, width: int = 16) -> None:
        super().__init__()
        w = width
        self.num_classes, self.width = num_classes, width
        self.features = nn.Sequential(
            ConvBN(4, w),
            ConvBN(w, 2 * w, 3, 2),
            ConvBN(2 * w, 2 * w),
            ConvBN(2 * w, 4 * w, 3, 2),
            ConvBN(4 * w, 4 * w),
            ConvBN(4 * w, 4 * w, 3, 2),
            nn.AdaptiveAvgPool2d(1),
            nn.Flatten(),
        )
        self.head = nn.Sequential(nn.Linear(4 * w + 2, 64), nn.SiLU(), nn.Linear(64, num_classes + 1))

    def forward(self, windows: torch.Tensor, sizes: torch.Tensor) -> torch.Tensor:
        return self.head(torch.cat([self.features(windows), sizes], dim=1))

    def fuse(self) -> Refiner:
        """Fold the batch norms into the convolutions, for inference (returns ``self``)."""
        return fused(self)


def size_features(boxes: np.ndarray) -> np.ndarray:
    """(N, 2): log of the box's geometric-mean side over :data:`SIZE_UNIT` and the log of
    its aspect (longer over shorter, so that it does not change with a quarter turn)."""
    w = np.maximum(boxes[:, 2] - boxes[:, 0], 1.0)
    h = np.maximum(boxes[:, 3] - boxes[:, 1], 1.0)
    return np.stack([np.log(np.sqrt(w * h) / SIZE_UNIT), np.log(np.maximum(w, h) / np.minimum(w, h))], axis=1)


def window(
    image: np.ndarray, centre: tuple[float, float], side: float, angle_deg: float = 0.0, size: int = CROP
) -> np.ndarray:
    """The square of ``side`` image pixels around ``centre``, turned by ``angle_deg``,
    scaled to ``size`` px (edge pixels repeated beyond the image)."""
    scale = size / max(side, 1.0)
    m = cv2.getRotationMatrix2D((float(centre[0]), float(centre[1])), angle_deg, scale)
    m[0, 2] += size / 2 - centre[0]
    m[1, 2] += size / 2 - centre[1]
    return cv2.warpAffine(image, m, (size, size), flags=cv2.INTER_AREA, borderMode=cv2.BORDER_REPLICATE)


def windows_of(rgb: np.ndarray, heights: np.ndarray | None, boxes: np.ndarray) -> np.ndarray:
    """(N, CROP, CROP, 4) float32: each box's window, unturned (see :func:`channels`);
    ``heights`` may have NaN where depth is missing."""
    heights = without_holes(heights)
    out = np.zeros((len(boxes), CROP, CROP, 4), np.float32)
    for i, (x1, y1, x2, y2) in enumerate(boxes[:, :4]):
        out[i] = channels(rgb, heights, ((x1 + x2) / 2, (y1 + y2) / 2), MARGIN * max(x2 - x1, y2 - y1))
    return out


def channels(
    rgb: np.ndarray,
    heights: np.ndarray | None,
    centre: tuple[float, float],
    side: float,
    angle_deg: float = 0.0,
) -> np.ndarray:
    """(CROP, CROP, 4) float32 network input of one :func:`window`: RGB in 0..1 and the
    height above the table (:func:`without_holes`) in :data:`HEIGHT_UNIT_M` (0
    everywhere without depth)."""
    out = np.zeros((CROP, CROP, 4), np.float32)
    out[..., :3] = window(rgb, centre, side, angle_deg).astype(np.float32) / 255.0
    if heights is not None:
        out[..., 3] = np.clip(window(heights, centre, side, angle_deg) / HEIGHT_UNIT_M, -1.0, 3.0)
    return out


def without_holes(heights: np.ndarray | None) -> np.ndarray | None:
    """Heights with 0 (the table) where depth is missing, before any window is cut: a
    hole's NaN would spread over the interpolated window (measured: 0.992 against 0.976
    mAP@0.5 on the seed-4242 set with the same weights)."""
    return None if heights is None else np.nan_to_num(heights, nan=0.0)


def to_input(windows: np.ndarray, sizes: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    x = torch.from_numpy(np.ascontiguousarray(windows)).permute(0, 3, 1, 2)
    return x.contiguous(memory_format=torch.channels_last), torch.from_numpy(sizes).float()


@torch.no_grad()
def probabilities(
    refiner: Refiner, rgb: np.ndarray, heights: np.ndarray | None, boxes: np.ndarray
) -> np.ndarray:
    """(N, classes + 1) class probabilities of the boxes (x1, y1, x2, y2 in image pixels)
    of an image and its heights above the table (None: no depth)."""
    if len(boxes) == 0:
        return np.zeros((0, refiner.num_classes + 1), np.float32)
    refiner.eval()
    x, s = to_input(windows_of(rgb, heights, boxes), size_features(boxes))
    return refiner(x, s).softmax(-1).numpy()


def refine(
    refiner: Refiner,
    rgb: np.ndarray,
    heights: np.ndarray | None,
    boxes: np.ndarray,
    scores: np.ndarray,
    conf: float,
    iou: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The detector's boxes (image pixels) and scores, with the refiner's classes from the
    image and its heights (None: no depth): scores
    become sqrt(detector score x refiner probability); those below ``conf`` go, and
    boxes of one class at one place are merged (NMS at ``iou``)."""
    from .infer import nms

    p = probabilities(refiner, rgb, heights, boxes)
    classes = p[:, :-1].argmax(1)
    new_scores = np.sqrt(scores * p[np.arange(len(p)), classes])
    keep = new_scores > conf
    boxes, new_scores, classes = boxes[keep], new_scores[keep], classes[keep]
    if len(boxes) == 0:
        return boxes, new_scores, classes
    shifted = torch.from_numpy(boxes + classes[:, None] * 10000.0).float()
    order = nms(shifted, torch.from_numpy(new_scores).float(), iou).numpy()
    return boxes[order], new_scores[order], classes[order]


# ------------------------------------------------------------------------ training


@dataclass(frozen=True)
class RefineConfig:
    data: str
    detector: str  # the detector's best.pt the refiner is added to
    out: str
    cell: str | None = None  # the cell config of the camera that took the dataset (its depth)
    epochs: int = 40
    batch: int = 64
    width: int = 16
    lr: float = 0.003
    seed: int = 0
    limit: int | None = None  # the first N training images (by name), as for the detector
    views: int = 4  # views of every object per epoch
    background: int = 3  # background windows per training image and view
    threads: int = 2


@dataclass
class LabelledImage:
    rgb: np.ndarray  # at the camera's size
    heights: np.ndarray | None  # above the table (m, :func:`without_holes`); None: no depth
    boxes: np.ndarray  # (N, 5): class, x1, y1, x2, y2 in pixels


def load_images(
    folder: Path, num_classes: int, cell: CellConfig | None, limit: int | None = None
) -> list[LabelledImage]:
    """The images of a split at full size with their boxes in pixels (the first ``limit``),
    and their heights above the table where the dataset has depth (``mlmd synth
    detection`` writes ``depth/<split>/<name>.png`` beside ``images/``) and ``cell`` gives
    the camera that took it."""
    files = image_files(folder)[:limit] if limit else image_files(folder)
    out = []
    for path in files:
        rgb, boxes = read_labelled(path, num_classes)
        out.append(LabelledImage(rgb, without_holes(_heights(path, rgb, cell)), boxes))
    return out


def _heights(image: Path, rgb: np.ndarray, cell: CellConfig | None) -> np.ndarray | None:
    depth_file = image.parents[2] / "depth" / image.parent.name / f"{image.stem}.png"
    if cell is None or not depth_file.is_file():
        return None
    depth = cv2.imread(str(depth_file), cv2.IMREAD_UNCHANGED)
    if depth is None or depth.shape != rgb.shape[:2]:
        raise DatasetError(f"{depth_file}: expected a {rgb.shape[1]}x{rgb.shape[0]} 16-bit depth image")
    k, pose = cell.camera.intrinsics.intrinsics(), cell.camera.pose.pose()
    capture = SceneCapture(rgb, depth, k, pose)
    return height_map(capture, cell.table.height, cell.camera.depth_unit_m)


def _views(
    item: LabelledImage, rng: np.random.Generator, background: int, background_class: int
) -> list[tuple[np.ndarray, np.ndarray, int]]:
    """(window, size features, class) of every object of an image, jittered and turned,
    and of ``background`` windows that hold no object."""
    out = []
    gt = item.boxes[:, 1:]
    for cls, x1, y1, x2, y2 in item.boxes:
        w, h = x2 - x1, y2 - y1
        # a detector's box: off by a few percent in place and size
        jitter = rng.normal(0, 0.05, 4) * np.array([w, h, w, h])
        box = np.array([x1, y1, x2, y2]) + jitter
        view = _one_view(item, box, rng)
        out.append((view, size_features(box[None])[0], int(cls)))
    sides = np.maximum(gt[:, 2] - gt[:, 0], gt[:, 3] - gt[:, 1]) if len(gt) else np.array([30.0])
    ih, iw = item.rgb.shape[:2]
    for _ in range(background):
        for _attempt in range(10):
            side = float(rng.choice(sides)) * rng.uniform(0.8, 1.2)
            if len(gt) and rng.random() < 0.5:  # beside an object, overlapping it a little
                g = gt[int(rng.integers(len(gt)))]
                angle = rng.uniform(0, 2 * math.pi)
                cx = (g[0] + g[2]) / 2 + math.cos(angle) * side * rng.uniform(0.7, 1.1)
                cy = (g[1] + g[3]) / 2 + math.sin(angle) * side * rng.uniform(0.7, 1.1)
            else:
                cx, cy = rng.uniform(side / 2, iw - side / 2), rng.uniform(side / 2, ih - side / 2)
            box = np.array([cx - side / 2, cy - side / 2, cx + side / 2, cy + side / 2])
            if not len(gt) or iou_matrix(box[None], gt).max() < 0.25:
                out.append((_one_view(item, box, rng), size_features(box[None])[0], background_class))
                break
    return out


def _one_view(item: LabelledImage, box: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    x1, y1, x2, y2 = box
    side = MARGIN * max(x2 - x1, y2 - y1) * rng.uniform(0.95, 1.05)
    heights = item.heights if rng.random() >= NO_DEPTH else None
    view = channels(item.rgb, heights, ((x1 + x2) / 2, (y1 + y2) / 2), side, float(rng.uniform(0, 360)))
    rgb = np.clip(view[..., :3] * 255.0 + 0.5, 0, 255).astype(np.uint8)
    view[..., :3] = recoloured(rgb, rng).astype(np.float32) / 255.0
    return view


def _accuracy(refiner: Refiner, items: list[LabelledImage], names: tuple[str, ...]) -> dict:
    """Per-class accuracy of the refiner on the ground-truth boxes of ``items``."""
    right = np.zeros(len(names)), np.zeros(len(names))
    for item in items:
        if not len(item.boxes):
            continue
        p = probabilities(refiner, item.rgb, item.heights, item.boxes[:, 1:])
        cls = item.boxes[:, 0].astype(int)
        np.add.at(right[0], cls, p.argmax(1) == cls)
        np.add.at(right[1], cls, 1)
    per_class = {n: float(r / t) for n, r, t in zip(names, *right, strict=True) if t}
    return {"accuracy": float(right[0].sum() / max(right[1].sum(), 1)), "per_class": per_class}


def train_refiner(cfg: RefineConfig, progress: bool = True) -> dict:
    """Train the refiner and write ``out/best.pt``: the detector's weights file with the
    refiner added (the ``learned`` detector then uses it). Returns the validation metrics.

    The refiner learns from the labelled boxes alone, never from the detector's output, so
    the detector's file is read again when the refiner is saved: the two may train side by
    side, and the refiner joins the detector's last ``best.pt``."""
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    spec = read_spec(Path(cfg.data))
    _detector_for(cfg.detector, spec.names)
    cell = load_cell_config(Path(cfg.cell)) if cfg.cell else None
    train_items = load_images(spec.train, len(spec.names), cell, cfg.limit)
    val_items = load_images(spec.val, len(spec.names), cell)
    model = Refiner(len(spec.names), cfg.width)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=5e-4)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    best, best_state, metrics = -1.0, None, {}
    steps_done, total = 0, None
    for epoch in range(cfg.epochs):
        rng = np.random.default_rng([cfg.seed, epoch])
        views = [
            v
            for _ in range(cfg.views)
            for item in train_items
            for v in _views(item, rng, cfg.background, len(spec.names))
        ]
        order = rng.permutation(len(views))
        steps = math.ceil(len(views) / cfg.batch)
        total = total or steps * cfg.epochs
        model.train()
        t0, loss_sum = time.monotonic(), 0.0
        for step in range(steps):
            idx = order[step * cfg.batch : (step + 1) * cfg.batch]
            x, s = to_input(np.stack([views[i][0] for i in idx]), np.stack([views[i][1] for i in idx]))
            y = torch.tensor([views[i][2] for i in idx])
            lr = cfg.lr * 0.5 * (1 + math.cos(math.pi * steps_done / total))
            for group in opt.param_groups:
                group["lr"] = lr
            loss = nn.functional.cross_entropy(model(x, s), y, label_smoothing=0.05)
            opt.zero_grad()
            loss.backward()
            opt.step()
            steps_done += 1
            loss_sum += float(loss.detach())
        metrics = {"epoch": epoch + 1, "loss": loss_sum / steps, **_accuracy(model, val_items, spec.names)}
        if metrics["accuracy"] >= best:
            best = metrics["accuracy"]
            best_state = {k: v.clone() for k, v in model.state_dict().items()}
            metrics["kept"] = True
        with (out / "refiner_metrics.jsonl").open("a") as f:
            f.write(json.dumps(metrics) + "\n")
        if progress:
            sys.stderr.write(
                f"refiner epoch {epoch + 1}/{cfg.epochs} loss {metrics['loss']:.3f} "
                f"val accuracy {metrics['accuracy']:.4f} ({time.monotonic() - t0:.0f} s)\n"
            )
    assert best_state is not None
    model.load_state_dict(best_state)
    state = _detector_for(cfg.detector, spec.names)
    state["refiner"] = {
        "model": {k: (v.half() if v.is_floating_point() else v) for k, v in model.state_dict().items()},
        "width": cfg.width,
        "train": asdict(cfg),
        "validation": {"accuracy": best},
    }
    torch.save(state, out / "best.pt")
    detector_metrics = Path(cfg.detector).parent / "metrics.jsonl"
    if detector_metrics.is_file():  # the detector's run, for shipping the file with both
        shutil.copyfile(detector_metrics, out / "metrics.jsonl")
    return metrics


def _detector_for(path: str, names: tuple[str, ...]) -> dict:
    """The detector's weights file, which must know the dataset's classes in its order."""
    detector = torch.load(path, map_location="cpu", weights_only=False)
    if tuple(detector["names"]) != tuple(names):
        raise DatasetError(f"{path}: a detector for {detector['names']}, the data has {list(names)}")
    return detector


def load_refiner(state: dict | None, num_classes: int) -> Refiner | None:
    """The refiner stored in a detector's weights file, ready for inference (None: none)."""
    if not state:
        return None
    refiner = Refiner(num_classes, int(state["width"]))
    refiner.load_state_dict({k: v.float() for k, v in state["model"].items()})
    return refiner.fuse().to(memory_format=torch.channels_last)
