"""Training the learned detector on a YOLO-format dataset, with resumable checkpoints.

Every epoch writes ``last.pt`` (model, optimiser, EMA, epoch, settings) into the output
folder; ``resume=True`` continues from it. Evaluated and kept is an exponential moving
average of the weights (``ema`` decay per step; 0 for the raw weights). The best model on
the validation split by mAP@0.5:0.95 is kept as ``best.pt`` (weights and class names only, what the detector
loads). A plain progress bar goes to stderr and one JSON line of metrics per evaluated
epoch to ``metrics.jsonl``.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from ..metrics import ImageResult, evaluate
from .data import DatasetError, augment, load_split, read_spec
from .infer import predict, to_tensor
from .loss import DetectionLoss
from .model import Detector, anchor_points, flatten, network_of
from .paste import pieces_of


@dataclass(frozen=True)
class TrainConfig:
    data: str
    out: str
    epochs: int = 60
    batch: int = 8
    size: int = 320
    width: int = 24
    head_width: int | None = None  # None: the network's default for ``width``
    crop: int | None = 192  # training windows (px of the network input); None: whole images
    lr: float = 0.002
    seed: int = 0
    limit: int | None = None  # the first N training images (by name), for small-data runs
    eval_every: int = 5
    threads: int = 2
    init: str | None = None  # a best.pt to start from (the network is fully convolutional,
    # so weights trained at one input size start another)
    paste: int = 4  # copy-paste: up to this many labelled pieces pasted into a view (0: off)
    ema: float = 0.995  # decay per step of the weights' moving average (0: off)


class EMA:
    """Exponential moving average of a model's weights and float buffers (batch-norm
    statistics), its decay ramped up over the first steps as YOLOv8's is, so that early
    averages do not hold on to the initial weights."""

    def __init__(self, model: Detector, decay: float, ramp: float = 100.0) -> None:
        self.model = Detector(
            model.num_classes, width=model.width, reg_max=model.reg_max, head_width=model.head_width
        )
        self.model.load_state_dict(model.state_dict())
        self.model.eval()
        for p in self.model.parameters():
            p.requires_grad_(False)
        self.decay, self.ramp, self.updates = decay, ramp, 0

    @torch.no_grad()
    def update(self, model: Detector) -> None:
        self.updates += 1
        d = self.decay * (1 - math.exp(-self.updates / self.ramp))
        source = model.state_dict()
        for k, v in self.model.state_dict().items():
            if v.is_floating_point():
                v.lerp_(source[k].detach(), 1 - d)  # exact where the weights did not move
            else:
                v.copy_(source[k])


def bar(done: int, total: int, text: str, start: float) -> None:
    filled = int(30 * done / max(total, 1))
    sys.stderr.write(
        f"\r[{'#' * filled}{'.' * (30 - filled)}] {done}/{total} {text} {time.monotonic() - start:.0f} s"
    )
    if done >= total:
        sys.stderr.write("\n")
    sys.stderr.flush()


def evaluate_model(model: Detector, samples, names) -> dict:
    results = []
    for i in range(0, len(samples), 8):
        chunk = samples[i : i + 8]
        for s, (boxes, scores, classes) in zip(
            chunk, predict(model, [s.image for s in chunk], conf=0.01), strict=True
        ):
            results.append(ImageResult(boxes, scores, classes, s.boxes[:, 1:], s.boxes[:, 0].astype(int)))
    return evaluate(results, names)


def train(cfg: TrainConfig, progress: bool = True, resume: bool = False) -> dict:
    """Train (or resume) and return the last evaluation's metrics."""
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    spec = read_spec(Path(cfg.data))
    train_set = load_split(spec.train, spec.names, cfg.size, cfg.limit)
    val_set = load_split(spec.val, spec.names, cfg.size)
    bank = [p for s in train_set for p in pieces_of(s.image, s.boxes)] if cfg.paste > 0 else []
    model = Detector(len(spec.names), width=cfg.width, head_width=cfg.head_width)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=5e-4)
    steps_per_epoch = math.ceil(len(train_set) / cfg.batch)
    total_steps = cfg.epochs * steps_per_epoch
    warmup = min(3 * steps_per_epoch, total_steps // 5)

    def lr_at(step: int) -> float:
        if step < warmup:
            return cfg.lr * (step + 1) / warmup
        return cfg.lr * (
            0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * (step - warmup) / max(total_steps - warmup, 1)))
        )

    start_epoch, best, metrics = 0, -1.0, {}
    last = out / "last.pt"
    if cfg.init and not (resume and last.is_file()):
        start = torch.load(cfg.init, map_location="cpu", weights_only=False)
        begun = network_of(start)
        if tuple(start["names"]) != tuple(spec.names) or (begun.width, begun.head_width) != (
            model.width,
            model.head_width,
        ):
            raise DatasetError(
                f"{cfg.init}: weights for classes {start['names']} at width {begun.width} (heads "
                f"{begun.head_width}), expected {list(spec.names)} at width {model.width} "
                f"(heads {model.head_width})"
            )
        model.load_state_dict(begun.state_dict())
    ema = EMA(model, cfg.ema) if cfg.ema > 0 else None
    if resume and last.is_file():
        state = torch.load(last, weights_only=False)
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        start_epoch, best = state["epoch"], state["best"]
        if ema is not None:
            ema.model.load_state_dict(state.get("ema") or state["model"])
            ema.updates = int(state.get("ema_updates", start_epoch * steps_per_epoch))
    loss_fn = DetectionLoss(len(spec.names), model.reg_max)
    for epoch in range(start_epoch, cfg.epochs):
        model.train()
        rng = np.random.default_rng([cfg.seed, epoch])
        order = rng.permutation(len(train_set))
        t0 = time.monotonic()
        sums = {"box": 0.0, "cls": 0.0, "dfl": 0.0}
        for step in range(steps_per_epoch):
            idx = order[step * cfg.batch : (step + 1) * cfg.batch]
            views = [augment(train_set[i], rng, cfg.crop, bank, cfg.paste) for i in idx]
            images = to_tensor([np.ascontiguousarray(v[0]) for v in views])
            targets = torch.from_numpy(
                np.concatenate([np.column_stack([np.full(len(v[1]), j), v[1]]) for j, v in enumerate(views)])
            ).float()
            for group in opt.param_groups:
                group["lr"] = lr_at(epoch * steps_per_epoch + step)
            box_logits, cls_logits, sizes = flatten(model(images))
            points, strides = anchor_points(sizes)
            loss, parts = loss_fn(box_logits, cls_logits, points, strides, targets)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 10.0)
            opt.step()
            if ema is not None:
                ema.update(model)
            for k in sums:
                sums[k] += parts[k]
            if progress:
                text = f"epoch {epoch + 1}/{cfg.epochs} " + " ".join(
                    f"{k} {v / (step + 1):.3f}" for k, v in sums.items()
                )
                bar(step + 1, steps_per_epoch, text, t0)
        record = {"epoch": epoch + 1, **{f"loss_{k}": v / steps_per_epoch for k, v in sums.items()}}
        kept = ema.model if ema is not None else model
        if (epoch + 1) % cfg.eval_every == 0 or epoch + 1 == cfg.epochs:
            metrics = evaluate_model(kept, val_set, spec.names)
            record.update({"map50": metrics["map50"], "map50_95": metrics["map50_95"]})
            if metrics["map50_95"] > best:
                best = metrics["map50_95"]
                save_weights(kept, spec.names, cfg, out / "best.pt")
            if progress:
                sys.stderr.write(
                    f"  val mAP@0.5 {metrics['map50']:.3f} mAP@0.5:0.95 {metrics['map50_95']:.3f}\n"
                )
        with (out / "metrics.jsonl").open("a") as f:
            f.write(json.dumps(record) + "\n")
        torch.save(
            {
                "model": model.state_dict(),
                "optimizer": opt.state_dict(),
                "epoch": epoch + 1,
                "best": best,
                "ema": ema.model.state_dict() if ema is not None else None,
                "ema_updates": ema.updates if ema is not None else 0,
            },
            last,
        )
    if not (out / "best.pt").is_file():
        save_weights(ema.model if ema is not None else model, spec.names, cfg, out / "best.pt")
    return metrics


def save_weights(model: Detector, names, cfg: TrainConfig, path: Path) -> None:
    """What the detector loads: the state dict, class names and network settings (fp16)."""
    state = {k: (v.half() if v.is_floating_point() else v) for k, v in model.state_dict().items()}
    torch.save(
        {
            "model": state,
            "names": list(names),
            "width": model.width,
            "head_width": model.head_width,
            "reg_max": model.reg_max,
            "size": cfg.size,
            "train": asdict(cfg),
        },
        path,
    )
