"""Decoding the network's outputs: boxes from distances, scores, NMS written in torch."""

from __future__ import annotations

import numpy as np
import torch

from .loss import box_iou
from .model import Detector, anchor_points, decode_distances, distances_to_boxes, flatten


def nms(boxes: torch.Tensor, scores: torch.Tensor, iou_threshold: float) -> torch.Tensor:
    """Greedy non-maximum suppression: indices of the kept boxes, best first."""
    order = scores.argsort(descending=True)
    boxes = boxes[order]
    ious = box_iou(boxes[:, None, :], boxes[None, :, :])
    keep = torch.ones(len(boxes), dtype=torch.bool)
    for i in range(len(boxes)):
        if keep[i]:
            suppress = ious[i] > iou_threshold
            suppress[: i + 1] = False
            keep &= ~suppress
    return order[keep]


def postprocess(
    outputs, reg_max: int, conf: float = 0.25, iou: float = 0.6, max_det: int = 100
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per image: boxes (N, 4) xyxy in input pixels, scores (N,), classes (N,)."""
    box_logits, cls_logits, sizes = flatten(outputs)
    points, strides = anchor_points(sizes)
    boxes = distances_to_boxes(points, decode_distances(box_logits, reg_max) * strides[:, None])
    scores = cls_logits.sigmoid()
    out = []
    for b in range(len(boxes)):
        best, cls = scores[b].max(-1)
        sel = best > conf
        bx, sc, cl = boxes[b][sel], best[sel], cls[sel]
        if len(sc) > 10 * max_det:
            top = sc.topk(10 * max_det).indices
            bx, sc, cl = bx[top], sc[top], cl[top]
        # class-wise NMS in one pass: boxes of different classes are shifted apart
        keep = nms(bx + cl[:, None].float() * 10000.0, sc, iou)[:max_det]
        out.append((bx[keep].numpy(), sc[keep].numpy(), cl[keep].numpy()))
    return out


def to_tensor(images: list[np.ndarray]) -> torch.Tensor:
    """RGB uint8 images (H, W, 3) to a float batch (B, 3, H, W) in [0, 1]."""
    return torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float().div(255.0)


@torch.no_grad()
def predict(model: Detector, images: list[np.ndarray], conf: float = 0.25, iou: float = 0.6):
    model.eval()
    # channels-last: oneDNN's convolutions ran 1.4x faster on it alone on this CPU (31 -> 22 ms
    # at 640x640, 2 threads); inside the bench's process the gain was lost in its noise
    x = to_tensor(images).contiguous(memory_format=torch.channels_last)
    return postprocess(model(x), model.reg_max, conf, iou)
