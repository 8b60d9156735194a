"""A small TimeSformer with divided space-time attention (paper eq. 1; Bertasius et al.).

Each block follows facebookresearch/TimeSformer's order: temporal attention over the
same patch in every frame (its output projection ``temporal_fc`` starts at zero, so a
fresh block is a pure spatial ViT block), then spatial attention over the patches of one
frame plus the CLS token, then the MLP. The CLS token joins every frame's spatial
attention and its per-frame results are averaged back into one token.

Tokens are kept as (batch, frames, patches, dim) rather than a flat sequence, which makes
the temporal/spatial regrouping two permutes. Space and time embeddings are learned and
interpolated when a clip has a different frame count or size than the model was built for.
"""

from __future__ import annotations

import copy
import itertools
import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

#: the difference channels a model may take, and how many difference images each adds
MOTION_KINDS = {"none": 0, "previous": 1, "ends": 2, "both": 3}
#: patch embeddings: ViT's single projection, a narrow conv stack, a wider CNN (hybrid)
STEMS = ("linear", "conv", "cnn")
#: what the classification head reads
POOLS = ("cls", "cls+mean")
#: channel widths of the ``cnn`` stem's stride-2 stages before the last (projecting) one
CNN_WIDTHS = (32, 64, 64)


def with_motion(video: torch.Tensor, motion: str) -> torch.Tensor:
    """RGB clips (B, T, 3, H, W) with their difference channels stacked on (dim 2).

    Each difference is written straight into its slice of the stacked clip: building the
    parts and concatenating them moved the clip through memory twice (3 of a 224 px
    clip's 36 ms)."""
    kinds = MOTION_KINDS[motion]
    if not kinds:
        return video
    b, t, c, h, w = video.shape
    out = video.new_empty((b, t, c * (1 + kinds), h, w))
    out[:, :, :c] = video
    j = c
    if motion in ("previous", "both"):
        out[:, :1, j : j + c] = 0
        torch.sub(video[:, 1:], video[:, :-1], out=out[:, 1:, j : j + c])
        j += c
    if motion in ("ends", "both"):
        torch.sub(video, video[:, :1], out=out[:, :, j : j + c])
        torch.sub(video, video[:, -1:], out=out[:, :, j + c : j + 2 * c])
    return out


@dataclass(frozen=True)
class VcmConfig:
    """The shape of the network. ``image_size`` is the square letterboxed frame side."""

    num_classes: int = 5
    frames: int = 8
    image_size: int = 112
    patch: int = 16
    dim: int = 128
    depth: int = 4
    heads: int = 4
    mlp_ratio: float = 4.0
    dropout: float = 0.0  # tiny datasets underfit on a CPU budget before they overfit
    drop_path: float = 0.05
    #: difference channels stacked onto each frame's RGB (3 more per kind): ``previous``,
    #: to the previous sampled frame (the hand and what it carries); ``ends``, to the clip's
    #: first and last frames (what has moved so far, and what is still to move: the scene
    #: before the hand enters and after it leaves); ``both``; or ``none``
    motion: str = "both"
    #: how a 16x16 patch becomes a token: ``linear`` (ViT's single projection, as in
    #: TimeSformer) or ``conv`` (a stride-2 3x3 convolution stack to the same grid, after
    #: Xiao et al. 2021, "Early convolutions help transformers see better")
    stem: str = "conv"
    #: what the head reads: ``cls`` (the CLS token, as in TimeSformer) or ``cls+mean`` (the
    #: CLS token plus the mean of every patch token, a global-average-pool shortcut that
    #: gives each token a direct gradient from the loss)
    pool: str = "cls"

    def __post_init__(self) -> None:
        if self.motion not in MOTION_KINDS:
            raise ValueError(f"motion must be one of {', '.join(MOTION_KINDS)}, got {self.motion!r}")
        if self.stem not in STEMS:
            raise ValueError(f"stem must be one of {', '.join(STEMS)}, got {self.stem!r}")
        if self.pool not in POOLS:
            raise ValueError(f"pool must be one of {', '.join(POOLS)}, got {self.pool!r}")

    @property
    def motion_kinds(self) -> int:
        """How many difference images are stacked onto each frame."""
        return MOTION_KINDS[self.motion]

    @property
    def keeps_ends(self) -> bool:
        """Whether clips for this model take the video's first and last frames as their ends."""
        return self.motion in ("ends", "both")

    @property
    def in_channels(self) -> int:
        return 3 * (1 + self.motion_kinds)

    @property
    def grid(self) -> int:
        return self.image_size // self.patch

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(data: dict) -> VcmConfig:
        known = {k: data[k] for k in VcmConfig.__dataclass_fields__ if k in data}
        if isinstance(known.get("motion"), bool):  # weights from before the motion kinds
            known["motion"] = "previous" if known["motion"] else "none"
        return VcmConfig(**known)


class Attention(nn.Module):
    """Multi-head self-attention: softmax(q k^T / sqrt(D_h)) v over the given token axis."""

    def __init__(self, dim: int, heads: int, dropout: float) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} is not divisible by heads {heads}")
        self.heads = heads
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)
        self.dropout = dropout

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]
        p = self.dropout if self.training else 0.0
        out = F.scaled_dot_product_attention(q, k, v, dropout_p=p)
        return self.proj(out.transpose(1, 2).reshape(b, n, d))


class DropPath(nn.Module):
    """Stochastic depth: drop a whole residual branch per sample while training."""

    def __init__(self, p: float) -> None:
        super().__init__()
        self.p = p

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = torch.rand((x.shape[0],) + (1,) * (x.ndim - 1), device=x.device) >= self.p
        return x * keep / (1.0 - self.p)


class DividedBlock(nn.Module):
    """One encoder block: temporal attention, spatial attention, MLP, each residual."""

    def __init__(self, cfg: VcmConfig, drop_path: float) -> None:
        super().__init__()
        d = cfg.dim
        self.temporal_norm = nn.LayerNorm(d)
        self.temporal_attn = Attention(d, cfg.heads, cfg.dropout)
        self.temporal_fc = nn.Linear(d, d)
        nn.init.zeros_(self.temporal_fc.weight)
        nn.init.zeros_(self.temporal_fc.bias)
        self.norm1 = nn.LayerNorm(d)
        self.attn = Attention(d, cfg.heads, cfg.dropout)
        self.norm2 = nn.LayerNorm(d)
        hidden = int(d * cfg.mlp_ratio)
        self.mlp = nn.Sequential(
            nn.Linear(d, hidden),
            nn.GELU(),
            nn.Dropout(cfg.dropout),
            nn.Linear(hidden, d),
            nn.Dropout(cfg.dropout),
        )
        self.drop_path = DropPath(drop_path)

    def forward(self, cls: torch.Tensor, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``cls`` (B, 1, D), ``x`` (B, T, N, D) -> the same shapes."""
        b, t, n, d = x.shape
        # temporal: each patch position attends over the frames
        xt = x.permute(0, 2, 1, 3).reshape(b * n, t, d)
        res = self.temporal_attn(self.temporal_norm(xt)).reshape(b, n, t, d).permute(0, 2, 1, 3)
        x = x + self.drop_path(self.temporal_fc(res))
        # spatial: each frame's patches attend to each other and to the CLS token
        xs = torch.cat([cls.repeat_interleave(t, dim=0), x.reshape(b * t, n, d)], dim=1)
        res = self.drop_path(self.attn(self.norm1(xs)))
        cls = cls + res[:, :1].reshape(b, t, d).mean(dim=1, keepdim=True)
        x = x + res[:, 1:].reshape(b, t, n, d)
        # MLP on every token
        cls = cls + self.drop_path(self.mlp(self.norm2(cls)))
        x = x + self.drop_path(self.mlp(self.norm2(x)))
        return cls, x


def conv_stem_widths(cfg: VcmConfig) -> list[int]:
    """Channel widths of a convolutional stem: input, then one per stride-2 stage before
    the last one (which projects to ``cfg.dim``). ``conv`` doubles from 16 up to dim / 2;
    ``cnn`` is a small CNN's 32-64-64 (its last width repeated for larger patches)."""
    stages = int(math.log2(cfg.patch))
    if cfg.stem == "cnn":
        hidden = [CNN_WIDTHS[min(i, len(CNN_WIDTHS) - 1)] for i in range(stages - 1)]
    else:
        hidden = [max(16, cfg.dim // 2 ** (stages - 1 - i)) for i in range(stages - 1)]
    return [cfg.in_channels, *hidden]


def make_stem(cfg: VcmConfig) -> nn.Module:
    """The patch embedding: frames (N, C, H, W) -> (N, dim, H / patch, W / patch)."""
    if cfg.stem == "linear":
        return nn.Conv2d(cfg.in_channels, cfg.dim, kernel_size=cfg.patch, stride=cfg.patch)
    if cfg.patch & (cfg.patch - 1) or cfg.patch < 4:
        raise ValueError(f"a conv stem needs a power-of-two patch of at least 4, got {cfg.patch}")
    widths = conv_stem_widths(cfg)
    layers: list[nn.Module] = []
    for a, b in itertools.pairwise(widths):
        layers += [
            nn.Conv2d(a, b, 3, stride=2, padding=1, bias=False),
            nn.BatchNorm2d(b),
            nn.ReLU(inplace=True),
        ]
    # the last stride-2 step projects straight to the token width, as a patchify would
    layers.append(nn.Conv2d(widths[-1], cfg.dim, 3, stride=2, padding=1))
    return nn.Sequential(*layers)


class Bfloat16Stem(nn.Module):
    """A trained stem run in bfloat16 and channels-last, for inference: on a CPU with
    native bfloat16 (AMX or AVX512-BF16) the 224 px ``cnn`` stem of 8 frames takes 9 ms
    against 23 in float32; its activations differ by bfloat16's rounding (0.3 %). Frames in
    float32, tokens out in float32: the attention blocks stay as they were trained."""

    def __init__(self, stem: nn.Module) -> None:
        super().__init__()
        self.stem = copy.deepcopy(stem).to(torch.bfloat16).to(memory_format=torch.channels_last)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        x = frames.to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
        return self.stem(x).float()


class TimeSformer(nn.Module):
    """Video (B, T, 3, H, W) float -> class logits (B, num_classes).

    The difference channels of ``cfg.motion`` are stacked onto the RGB channels here, so
    callers always pass plain RGB clips."""

    def __init__(self, cfg: VcmConfig) -> None:
        super().__init__()
        if cfg.image_size % cfg.patch:
            raise ValueError(f"image_size {cfg.image_size} is not a multiple of patch {cfg.patch}")
        self.cfg = cfg
        self.patch_embed = make_stem(cfg)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, cfg.dim))
        # index 0 is the CLS token's position, the rest the patch grid in row order
        self.pos_embed = nn.Parameter(torch.zeros(1, cfg.grid * cfg.grid + 1, cfg.dim))
        self.time_embed = nn.Parameter(torch.zeros(1, cfg.frames, cfg.dim))
        self.embed_drop = nn.Dropout(cfg.dropout)
        rates = [cfg.drop_path * i / max(1, cfg.depth - 1) for i in range(cfg.depth)]
        self.blocks = nn.ModuleList(DividedBlock(cfg, r) for r in rates)
        self.norm = nn.LayerNorm(cfg.dim)
        self.head = nn.Linear(cfg.dim, cfg.num_classes)
        self._init_weights()

    def _init_weights(self) -> None:
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.trunc_normal_(self.time_embed, std=0.02)
        nn.init.trunc_normal_(self.cls_token, std=0.02)
        for name, m in self.named_modules():
            if isinstance(m, nn.Linear) and not name.endswith("temporal_fc"):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)
            elif isinstance(m, nn.LayerNorm):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def space_embedding(self, gh: int, gw: int) -> torch.Tensor:
        """Position embeddings for a gh x gw patch grid (bicubic from the trained grid)."""
        cls_pos, grid = self.pos_embed[:, :1], self.pos_embed[:, 1:]
        g = self.cfg.grid
        if (gh, gw) != (g, g):
            grid = grid.reshape(1, g, g, -1).permute(0, 3, 1, 2)
            grid = F.interpolate(grid, size=(gh, gw), mode="bicubic", align_corners=False)
            grid = grid.permute(0, 2, 3, 1).reshape(1, gh * gw, -1)
        return torch.cat([cls_pos, grid], dim=1)

    def time_embedding(self, t: int) -> torch.Tensor:
        """Time embeddings for ``t`` frames (linear from the trained frame count)."""
        if t == self.cfg.frames:
            return self.time_embed
        te = F.interpolate(self.time_embed.transpose(1, 2), size=t, mode="linear", align_corners=False)
        return te.transpose(1, 2)

    def forward(self, video: torch.Tensor) -> torch.Tensor:
        video = with_motion(video, self.cfg.motion)
        b, t, c, h, w = video.shape
        p = self.cfg.patch
        if h % p or w % p:
            raise ValueError(f"frame size {h}x{w} is not a multiple of the patch size {p}")
        x = self.patch_embed(video.reshape(b * t, c, h, w))  # (B*T, D, gh, gw)
        gh, gw = x.shape[-2:]
        x = x.flatten(2).transpose(1, 2)  # (B*T, N, D)
        pos = self.space_embedding(gh, gw)
        x = x + pos[:, 1:]
        n, d = x.shape[1], x.shape[2]
        x = x.reshape(b, t, n, d) + self.time_embedding(t).unsqueeze(2)
        cls = self.cls_token.expand(b, -1, -1) + pos[:, :1]
        x, cls = self.embed_drop(x), self.embed_drop(cls)
        for block in self.blocks:
            cls, x = block(cls, x)
        if self.cfg.pool == "cls+mean":
            return self.head(self.norm(cls[:, 0] + x.mean(dim=(1, 2))))
        return self.head(self.norm(cls[:, 0]))


def count_parameters(model: nn.Module) -> int:
    """Every trainable parameter."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def count_flops(cfg: VcmConfig, frames: int | None = None, image_size: int | None = None) -> int:
    """Floating-point operations of one forward pass of one clip, counted by hand.

    A multiply-add counts as 2 FLOPs. Counted: the patch embedding, every linear layer,
    both attention matrix products (q k^T and attention x v) in temporal and spatial
    attention, the softmax (about 5 per score: max, subtract, exp, sum, divide), the
    layer norms (about 8 per element), GELU (about 8 per element), the residual adds and
    the head. Ignored: dropout (off at inference) and reshapes.
    """
    t = frames or cfg.frames
    side = image_size or cfg.image_size
    g = side // cfg.patch
    n, d, h = g * g, cfg.dim, int(cfg.dim * cfg.mlp_ratio)
    tokens = t * n
    if cfg.stem != "linear":
        flops = 0
        widths = [*conv_stem_widths(cfg), d]
        for i, (a, b) in enumerate(itertools.pairwise(widths)):
            out_side = side // 2 ** (i + 1)
            flops += t * out_side * out_side * b * (2 * a * 9 + 4)  # conv, then BN and ReLU
    else:
        flops = 2 * tokens * (cfg.in_channels * cfg.patch * cfg.patch) * d + tokens * d  # patch conv + bias
    flops += cfg.motion_kinds * t * 3 * side * side  # the frame differences
    flops += 2 * tokens * d  # space and time embedding adds

    def attention(groups: int, length: int) -> int:
        # qkv and output projection, q k^T and attn v, softmax over the scores
        linear = 2 * groups * length * d * (3 * d) + 2 * groups * length * d * d
        products = 2 * (2 * groups * length * length * d)
        softmax = 5 * groups * cfg.heads * length * length
        return linear + products + softmax

    per_block = 0
    per_block += 8 * tokens * d + attention(n, t) + 2 * tokens * d * d + tokens * d  # temporal, fc, add
    per_block += 8 * (tokens + t) * d + attention(t, n + 1) + (tokens + t) * d  # spatial, add
    per_block += 8 * (tokens + 1) * d + 2 * (tokens + 1) * (2 * d * h) + 8 * (tokens + 1) * h  # MLP
    per_block += (tokens + 1) * d  # MLP residual
    flops += cfg.depth * per_block
    if cfg.pool == "cls+mean":
        flops += tokens * d + d  # the mean over the patch tokens, added to the CLS token
    flops += 8 * d + 2 * d * cfg.num_classes  # final norm and head on the CLS token
    return int(flops)


def describe(cfg: VcmConfig) -> str:
    """One line for logs: size and cost of this configuration."""
    params = count_parameters(TimeSformer(cfg))
    return (
        f"TimeSformer {cfg.frames}x{cfg.image_size}^2, patch {cfg.patch}, dim {cfg.dim}, depth {cfg.depth}, "
        f"{cfg.heads} heads: {params / 1e6:.2f} M parameters, {count_flops(cfg) / 1e9:.2f} GFLOPs"
    )
