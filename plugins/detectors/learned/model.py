"""The network: a small CSP backbone, a two-level feature pyramid, decoupled heads.

Anchor-free in the manner of YOLOv8: every cell of the stride-8 and stride-16 grids
predicts class scores and the distances from its centre to the four box edges (left,
top, right, bottom), each distance as a distribution over ``reg_max`` bins (distribution
focal loss); the expected value times the stride is the distance in pixels.
"""

from __future__ import annotations

from typing import TypeVar

import torch
from torch import nn

STRIDES = (8, 16)

ModuleT = TypeVar("ModuleT", bound=nn.Module)


class ConvBN(nn.Module):
    """Convolution, batch norm, SiLU."""

    def __init__(self, c_in: int, c_out: int, k: int = 3, s: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, k, s, k // 2, bias=False)
        self.bn = nn.BatchNorm2d(c_out)
        self.act = nn.SiLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.bn(self.conv(x)))

    @torch.no_grad()
    def fuse(self) -> None:
        """Fold the batch norm's running statistics into the convolution (inference only:
        the same outputs for one pass less over every feature map)."""
        if isinstance(self.bn, nn.Identity):
            return
        scale = self.bn.weight / torch.sqrt(self.bn.running_var + self.bn.eps)
        conv = nn.Conv2d(
            self.conv.in_channels,
            self.conv.out_channels,
            self.conv.kernel_size,
            self.conv.stride,
            self.conv.padding,
            bias=True,
        )
        conv.weight.copy_(self.conv.weight * scale[:, None, None, None])
        conv.bias.copy_(self.bn.bias - self.bn.running_mean * scale)
        self.conv, self.bn = conv, nn.Identity()


def fused(model: ModuleT) -> ModuleT:
    """``model`` in eval mode with every :class:`ConvBN`'s batch norm folded in."""
    model.eval()
    for m in model.modules():
        if isinstance(m, ConvBN):
            m.fuse()
    return model


class Bottleneck(nn.Module):
    def __init__(self, c: int) -> None:
        super().__init__()
        self.a, self.b = ConvBN(c, c), ConvBN(c, c)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.b(self.a(x))


class CSP(nn.Module):
    """Cross-stage partial block (C2f-like): split, a chain of bottlenecks, concatenate all."""

    def __init__(self, c_in: int, c_out: int, n: int = 1) -> None:
        super().__init__()
        self.hidden = c_out // 2
        self.stem = ConvBN(c_in, 2 * self.hidden, 1)
        self.blocks = nn.ModuleList(Bottleneck(self.hidden) for _ in range(n))
        self.out = ConvBN((2 + n) * self.hidden, c_out, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        parts = list(self.stem(x).split(self.hidden, dim=1))
        for block in self.blocks:
            parts.append(block(parts[-1]))
        return self.out(torch.cat(parts, dim=1))


class SPPF(nn.Module):
    """Spatial pyramid pooling, fast: three chained 5x5 max pools concatenated."""

    def __init__(self, c: int) -> None:
        super().__init__()
        self.a = ConvBN(c, c // 2, 1)
        self.pool = nn.MaxPool2d(5, 1, 2)
        self.b = ConvBN(c * 2, c, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.a(x)
        p1 = self.pool(x)
        p2 = self.pool(p1)
        return self.b(torch.cat([x, p1, p2, self.pool(p2)], dim=1))


class Head(nn.Module):
    """Decoupled head of one level: a box branch (4 x reg_max) and a class branch."""

    def __init__(self, c: int, num_classes: int, reg_max: int, width: int) -> None:
        super().__init__()
        self.box = nn.Sequential(ConvBN(c, width), ConvBN(width, width), nn.Conv2d(width, 4 * reg_max, 1))
        self.cls = nn.Sequential(ConvBN(c, width), ConvBN(width, width), nn.Conv2d(width, num_classes, 1))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.box(x), self.cls(x)


class Detector(nn.Module):
    """The whole network. ``forward`` returns per level (box logits, class logits)."""

    def __init__(
        self, num_classes: int, width: int = 32, reg_max: int = 16, head_width: int | None = None
    ) -> None:
        super().__init__()
        w = width
        self.num_classes, self.reg_max, self.width = num_classes, reg_max, width
        # the heads run at the finest grid, so their width sets most of the cost (half the
        # FLOPs at the default); weights files from before this setting used the default
        self.head_width = head_width or max(2 * w, 64)
        self.stem = nn.Sequential(ConvBN(3, w // 2, 3, 2), ConvBN(w // 2, w, 3, 2), CSP(w, w, 1))
        self.down3 = nn.Sequential(ConvBN(w, 2 * w, 3, 2), CSP(2 * w, 2 * w, 2))  # stride 8
        self.down4 = nn.Sequential(ConvBN(2 * w, 4 * w, 3, 2), CSP(4 * w, 4 * w, 2), SPPF(4 * w))  # 16
        self.up = nn.Upsample(scale_factor=2, mode="nearest")
        self.fuse3 = CSP(6 * w, 2 * w, 1)
        self.reduce = ConvBN(2 * w, 2 * w, 3, 2)
        self.fuse4 = CSP(6 * w, 4 * w, 1)
        head = self.head_width
        self.heads = nn.ModuleList(
            [Head(2 * w, num_classes, reg_max, head), Head(4 * w, num_classes, reg_max, head)]
        )
        # a prior of a few objects per image, so early class scores are low (YOLOv8's bias init)
        for h in self.heads:
            nn.init.constant_(h.cls[-1].bias, -4.6)
            nn.init.constant_(h.box[-1].bias, 1.0)

    def fuse(self) -> Detector:
        """Fold every batch norm into its convolution, for inference (returns ``self``)."""
        return fused(self)

    def forward(self, x: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        p3 = self.down3(self.stem(x))
        p4 = self.down4(p3)
        n3 = self.fuse3(torch.cat([self.up(p4), p3], dim=1))
        n4 = self.fuse4(torch.cat([self.reduce(n3), p4], dim=1))
        return [self.heads[0](n3), self.heads[1](n4)]


def network_of(state: dict) -> Detector:
    """The network a weights file describes (class names, width, heads, DFL bins), with its
    weights loaded."""
    model = Detector(
        len(state["names"]),
        width=int(state["width"]),
        reg_max=int(state["reg_max"]),
        head_width=state.get("head_width"),  # None in files from before the setting
    )
    model.load_state_dict({k: v.float() for k, v in state["model"].items()})
    return model


def anchor_points(sizes: list[tuple[int, int]], device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Cell centres (A, 2) in input pixels and their strides (A,), level after level."""
    points, strides = [], []
    for (h, w), s in zip(sizes, STRIDES, strict=True):
        ys, xs = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
        points.append(torch.stack([xs, ys], dim=-1).reshape(-1, 2).float().add(0.5).mul(s))
        strides.append(torch.full((h * w,), float(s), device=device))
    return torch.cat(points), torch.cat(strides)


def flatten(outputs: list[tuple[torch.Tensor, torch.Tensor]]) -> tuple[torch.Tensor, torch.Tensor, list]:
    """Per level outputs to (B, A, 4*reg_max) box logits, (B, A, C) class logits, grid sizes."""
    boxes, classes, sizes = [], [], []
    for box, cls in outputs:
        _, _, h, w = box.shape
        sizes.append((h, w))
        boxes.append(box.flatten(2).transpose(1, 2))
        classes.append(cls.flatten(2).transpose(1, 2))
    return torch.cat(boxes, 1), torch.cat(classes, 1), sizes


def decode_distances(box_logits: torch.Tensor, reg_max: int) -> torch.Tensor:
    """DFL: (B, A, 4*reg_max) logits to expected (B, A, 4) distances in stride units."""
    b, a, _ = box_logits.shape
    prob = box_logits.view(b, a, 4, reg_max).softmax(-1)
    return prob @ torch.arange(reg_max, dtype=prob.dtype, device=prob.device)


def distances_to_boxes(points: torch.Tensor, ltrb: torch.Tensor) -> torch.Tensor:
    """Cell centres (A, 2) and distances (..., A, 4) in pixels to boxes (..., A, 4) xyxy."""
    return torch.cat([points - ltrb[..., :2], points + ltrb[..., 2:]], dim=-1)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def count_flops(model: nn.Module, size: int) -> float:
    """Multiply-accumulates x 2 of one forward pass at ``size`` x ``size``."""
    return flops_of(model, torch.zeros(1, 3, size, size))


def flops_of(model: nn.Module, *inputs: torch.Tensor) -> float:
    """Multiply-accumulates x 2 of one forward pass on ``inputs`` (convolutions and linear
    layers)."""
    total = 0.0

    def hook(module: nn.Module, _inputs, output: torch.Tensor) -> None:
        nonlocal total
        if isinstance(module, nn.Conv2d):
            k = module.kernel_size[0] * module.kernel_size[1] * module.in_channels // module.groups
            total += 2.0 * k * output.numel()
        else:
            total += 2.0 * module.in_features * output.numel()

    layers = [m for m in model.modules() if isinstance(m, (nn.Conv2d, nn.Linear))]
    handles = [m.register_forward_hook(hook) for m in layers]
    was_training = model.training
    model.eval()
    with torch.no_grad():
        model(*inputs)
    model.train(was_training)
    for h in handles:
        h.remove()
    return total
