"""Training loss: task-aligned label assignment (TAL), BCE, CIoU and distribution focal loss.

TAL (TOOD, as YOLOv8 uses it): for every ground-truth box, the candidate cells are those
whose centre lies inside it; each candidate's alignment is ``score^alpha * IoU^beta``
(its predicted score for the box's class and its predicted box's IoU with it), and the
``topk`` best aligned become positives. A cell claimed by several boxes keeps the one it
overlaps most. Class targets are the alignment, normalised per box to its best IoU, so a
well-localised prediction is asked for a high score (an IoU-aware classification).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from .model import decode_distances, distances_to_boxes


def box_iou(a: torch.Tensor, b: torch.Tensor, eps: float = 1e-7) -> torch.Tensor:
    """IoU of boxes (..., 4) and (..., 4) xyxy, broadcasting."""
    lt = torch.maximum(a[..., :2], b[..., :2])
    rb = torch.minimum(a[..., 2:], b[..., 2:])
    inter = (rb - lt).clamp(min=0).prod(-1)
    area_a = (a[..., 2:] - a[..., :2]).clamp(min=0).prod(-1)
    area_b = (b[..., 2:] - b[..., :2]).clamp(min=0).prod(-1)
    return inter / (area_a + area_b - inter + eps)


def ciou(a: torch.Tensor, b: torch.Tensor, eps: float = 1e-7) -> torch.Tensor:
    """Complete IoU of matched boxes (N, 4): IoU less centre distance and aspect terms."""
    iou = box_iou(a, b, eps)
    enclose = torch.maximum(a[:, 2:], b[:, 2:]) - torch.minimum(a[:, :2], b[:, :2])
    c2 = (enclose**2).sum(-1) + eps
    rho2 = (((a[:, :2] + a[:, 2:]) - (b[:, :2] + b[:, 2:])) ** 2).sum(-1) / 4
    wa, ha = a[:, 2] - a[:, 0], (a[:, 3] - a[:, 1]).clamp(min=eps)
    wb, hb = b[:, 2] - b[:, 0], (b[:, 3] - b[:, 1]).clamp(min=eps)
    v = (4 / math.pi**2) * (torch.atan(wb / hb) - torch.atan(wa / ha)) ** 2
    with torch.no_grad():
        alpha = v / (v - iou + (1 + eps))
    return iou - (rho2 / c2 + v * alpha)


class DetectionLoss:
    """Loss of one batch. ``targets``: (M, 6) rows of (image index, class, x1, y1, x2, y2) px."""

    def __init__(self, num_classes: int, reg_max: int, topk: int = 10, alpha: float = 0.5, beta: float = 6.0):
        self.nc, self.reg_max, self.topk, self.alpha, self.beta = num_classes, reg_max, topk, alpha, beta
        self.weights = {"box": 7.5, "cls": 0.5, "dfl": 1.5}  # YOLOv8's gains

    def __call__(
        self,
        box_logits: torch.Tensor,
        cls_logits: torch.Tensor,
        points: torch.Tensor,
        strides: torch.Tensor,
        targets: torch.Tensor,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        b, a, _ = cls_logits.shape
        dist = decode_distances(box_logits, self.reg_max)  # stride units
        pred_boxes = distances_to_boxes(points, dist * strides[:, None])  # (B, A, 4) px
        target_scores = torch.zeros_like(cls_logits)
        target_boxes = torch.zeros_like(pred_boxes)
        fg = torch.zeros(b, a, dtype=torch.bool)
        with torch.no_grad():
            scores = cls_logits.sigmoid()
            for i in range(b):
                gt = targets[targets[:, 0] == i]
                if len(gt) == 0:
                    continue
                self._assign(i, gt, scores[i], pred_boxes[i], points, target_scores, target_boxes, fg)
        norm = max(float(target_scores.sum()), 1.0)
        loss_cls = F.binary_cross_entropy_with_logits(cls_logits, target_scores, reduction="sum") / norm
        if fg.any():
            weight = target_scores.sum(-1)[fg]
            loss_box = ((1.0 - ciou(pred_boxes[fg], target_boxes[fg])) * weight).sum() / norm
            s = strides[None].expand(b, a)[fg][:, None]
            pts = points[None].expand(b, a, 2)[fg]
            ltrb = torch.cat([pts - target_boxes[fg][:, :2], target_boxes[fg][:, 2:] - pts], -1) / s
            loss_dfl = (self._dfl(box_logits[fg].view(-1, 4, self.reg_max), ltrb) * weight).sum() / norm
        else:
            loss_box = loss_dfl = box_logits.sum() * 0.0
        total = (
            self.weights["box"] * loss_box + self.weights["cls"] * loss_cls + self.weights["dfl"] * loss_dfl
        )
        parts = {
            "box": float(loss_box.detach()),
            "cls": float(loss_cls.detach()),
            "dfl": float(loss_dfl.detach()),
        }
        return total * b, parts

    def _assign(self, i, gt, scores, pred_boxes, points, target_scores, target_boxes, fg) -> None:
        cls = gt[:, 1].long()
        boxes = gt[:, 2:6]
        inside = (
            (points[None, :, 0] > boxes[:, None, 0])
            & (points[None, :, 0] < boxes[:, None, 2])
            & (points[None, :, 1] > boxes[:, None, 1])
            & (points[None, :, 1] < boxes[:, None, 3])
        )  # (M, A)
        ious = box_iou(boxes[:, None, :], pred_boxes[None, :, :]).clamp(min=0) * inside
        align = scores[:, cls].T.pow(self.alpha) * ious.pow(self.beta) * inside
        k = min(self.topk, align.shape[1])
        top = align.topk(k, dim=1).indices
        chosen = torch.zeros_like(inside)
        chosen.scatter_(1, top, True)
        chosen &= inside
        # tiny boxes that hold no cell centre take the nearest cell
        empty = chosen.sum(1) == 0
        if empty.any():
            centres = (boxes[empty, :2] + boxes[empty, 2:]) / 2
            nearest = torch.cdist(centres, points).argmin(1)
            chosen[empty.nonzero().squeeze(1), nearest] = True
        claims = chosen.sum(0)
        if (claims > 1).any():
            best = ious.argmax(0)
            multi = claims > 1
            chosen[:, multi] = False
            chosen[best[multi], multi.nonzero().squeeze(1)] = True
        owner = chosen.float().argmax(0)
        pos = chosen.any(0)
        align = align * chosen
        max_align = align.max(1, keepdim=True).values.clamp(min=1e-9)
        max_iou = (ious * chosen).max(1, keepdim=True).values
        norm_align = (align / max_align * max_iou).max(0).values  # (A,)
        fg[i] = pos
        target_boxes[i, pos] = boxes[owner[pos]]
        target_scores[i, pos, cls[owner[pos]]] = norm_align[pos]

    def _dfl(self, logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Distribution focal loss: cross-entropy to the two bins around the target distance."""
        target = target.clamp(0, self.reg_max - 1 - 0.01)
        left = target.long()
        wl = left + 1 - target
        wr = 1 - wl
        logp = F.log_softmax(logits, -1)
        loss = -(
            logp.gather(-1, left[..., None]).squeeze(-1) * wl
            + logp.gather(-1, (left + 1)[..., None]).squeeze(-1) * wr
        )
        return loss.mean(-1)
