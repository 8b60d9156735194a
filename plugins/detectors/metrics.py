"""Detection metrics: average precision per class at IoU thresholds (COCO-style), mAP."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

IOU_THRESHOLDS = tuple(np.round(np.arange(0.5, 0.96, 0.05), 2))


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of every box of ``a`` (N, 4) with every box of ``b`` (M, 4), xyxy."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)))
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.clip(rb - lt, 0, None).prod(-1)
    area_a = (a[:, 2:] - a[:, :2]).prod(-1)
    area_b = (b[:, 2:] - b[:, :2]).prod(-1)
    return inter / (area_a[:, None] + area_b[None, :] - inter + 1e-12)


@dataclass(frozen=True)
class ImageResult:
    """One image: predicted boxes/scores/classes and ground-truth boxes/classes."""

    boxes: np.ndarray
    scores: np.ndarray
    classes: np.ndarray
    gt_boxes: np.ndarray
    gt_classes: np.ndarray


def average_precision(recall: np.ndarray, precision: np.ndarray) -> float:
    """Area under the interpolated precision-recall curve, sampled at 101 recall points."""
    r = np.concatenate([[0.0], recall, [1.0]])
    p = np.concatenate([[1.0], precision, [0.0]])
    p = np.flip(np.maximum.accumulate(np.flip(p)))
    grid = np.linspace(0, 1, 101)
    idx = np.searchsorted(r, grid, side="left")
    return float(np.mean(p[np.clip(idx, 0, len(p) - 1)]))


def evaluate(results: Sequence[ImageResult], class_names: Sequence[str]) -> dict:
    """mAP@0.5, mAP@0.5:0.95 and AP@0.5 per class over ``results``.

    Classes without ground truth in the set are left out of the means.
    """
    ap = np.full((len(class_names), len(IOU_THRESHOLDS)), np.nan)
    for c in range(len(class_names)):
        n_gt = sum(int(np.sum(r.gt_classes == c)) for r in results)
        if n_gt == 0:
            continue
        scores, hits = [], []
        for r in results:
            sel = r.classes == c
            boxes, sc = r.boxes[sel], r.scores[sel]
            gts = r.gt_boxes[r.gt_classes == c]
            order = np.argsort(-sc)
            boxes, sc = boxes[order], sc[order]
            ious = iou_matrix(boxes, gts)
            hit = np.zeros((len(boxes), len(IOU_THRESHOLDS)), bool)
            for t, thr in enumerate(IOU_THRESHOLDS):
                taken = np.zeros(len(gts), bool)
                for i in range(len(boxes)):
                    if len(gts) == 0:
                        break
                    cand = np.where(~taken, ious[i], -1.0)
                    j = int(np.argmax(cand))
                    if cand[j] >= thr:
                        taken[j] = True
                        hit[i, t] = True
            scores.append(sc)
            hits.append(hit)
        sc = np.concatenate(scores) if scores else np.zeros(0)
        hit = np.concatenate(hits) if hits else np.zeros((0, len(IOU_THRESHOLDS)), bool)
        order = np.argsort(-sc, kind="stable")
        hit = hit[order]
        for t in range(len(IOU_THRESHOLDS)):
            tp = np.cumsum(hit[:, t])
            fp = np.cumsum(~hit[:, t])
            recall = tp / n_gt
            precision = tp / np.maximum(tp + fp, 1)
            ap[c, t] = average_precision(recall, precision) if len(tp) else 0.0
    present = ~np.isnan(ap[:, 0])
    return {
        "map50": float(np.mean(ap[present, 0])) if present.any() else 0.0,
        "map50_95": float(np.mean(ap[present])) if present.any() else 0.0,
        "per_class_ap50": {class_names[c]: float(ap[c, 0]) for c in range(len(class_names)) if present[c]},
    }
