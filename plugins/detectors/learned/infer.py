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
    out = []
    for b in range(len(box_logits)):
        best, cls = cls_logits[b].max(-1)
        best = best.sigmoid()  # the best class's logit decides: the sigmoid keeps the order
        sel = torch.nonzero(best > conf).squeeze(1)
        if len(sel) > 10 * max_det:
            sel = sel[best[sel].topk(10 * max_det).indices]
        # only the cells above the threshold have their distances decoded (a few of 5000)
        ltrb = decode_distances(box_logits[b, sel][None], reg_max)[0] * strides[sel, None]
        bx, sc, cl = distances_to_boxes(points[sel], ltrb), best[sel], cls[sel]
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
