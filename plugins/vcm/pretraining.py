"""Pretraining the VCM's backbone on unlabelled cell activity, and starting from it.

The paper's TimeSformer starts from weights learnt on Kinetics; ours starts from weights
learnt here, on demos of random carries that ``mlmd synth activity`` renders (no task, no
video type). Such a folder holds the videos, one or more ``manifest*.csv`` (a ``path``
column, ``lighting``, and one integer column per attribute) and ``attributes.json``
(each attribute's number of classes). The network learns every attribute at once: one
head of logits per attribute, side by side in the output.

``mlmd train vcm --pretrain`` writes ``backbone.pt``; ``mlmd train vcm --init backbone.pt``
fine-tunes a classifier from it (every weight but the head's).
"""

from __future__ import annotations

import csv
import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from mlmd.components import StageError

from .model import TimeSformer, VcmConfig
from .ship import sha256

ATTRIBUTES_FILE = "attributes.json"
BACKBONE_FORMAT = 1
BACKBONE_KIND = "vcm-backbone"


@dataclass(frozen=True)
class ActivityItem:
    """One activity video and its attribute values (in the order of the folder's heads)."""

    path: Path
    attributes: tuple[int, ...]
    lighting: str = "unknown"
    video_type: str = "activity"  # what the training summaries group by

    @property
    def label(self) -> tuple[int, ...]:
        return self.attributes


def read_heads(root: Path) -> dict[str, int]:
    """The attributes of an activity folder and their class counts."""
    path = Path(root) / ATTRIBUTES_FILE
    if not path.is_file():
        raise StageError(f"{path}: not found; an activity folder is what `mlmd synth activity` writes")
    try:
        heads = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise StageError(f"{path}: not JSON ({exc})") from exc
    counts_ok = isinstance(heads, dict) and all(isinstance(v, int) and v >= 2 for v in heads.values())
    if not heads or not counts_ok:
        raise StageError(f"{path}: expected an object of attribute name to class count (>= 2), got {heads!r}")
    return heads


def scan_activity(root: Path) -> tuple[list[ActivityItem], dict[str, int]]:
    """Every activity video of ``root`` with its attributes, and the heads."""
    root = Path(root)
    heads = read_heads(root)
    manifests = sorted(root.glob("manifest*.csv"))
    if not manifests:
        raise StageError(f"{root}: no manifest*.csv")
    items = []
    for manifest in manifests:
        with manifest.open(newline="") as f:
            for line, row in enumerate(csv.DictReader(f), start=2):
                items.append(_item(root, manifest, line, row, heads))
    if not items:
        raise StageError(f"{root}: the manifests list no videos")
    return sorted(items, key=lambda it: it.path.name), heads


def _item(root: Path, manifest: Path, line: int, row: dict, heads: dict[str, int]) -> ActivityItem:
    values = []
    for name, n in heads.items():
        try:
            value = int(row[name])
        except (KeyError, TypeError, ValueError):
            raise StageError(f"{manifest}:{line}: column {name!r}: expected an integer") from None
        if not 0 <= value < n:
            raise StageError(f"{manifest}:{line}: column {name!r}: expected 0 to {n - 1}, got {value}")
        values.append(value)
    path = root / str(row.get("path", ""))
    if not path.is_file():
        raise StageError(f"{manifest}:{line}: video {path} not found")
    return ActivityItem(path, tuple(values), row.get("lighting") or "unknown")


def split_activity(
    items: Sequence[ActivityItem], val_fraction: float, seed: int
) -> tuple[list[ActivityItem], list[ActivityItem]]:
    """A random (train, validation) split."""
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
    order = np.random.default_rng(seed).permutation(len(items))
    n_val = max(1, round(len(items) * val_fraction))
    return [items[i] for i in order[n_val:]], [items[i] for i in order[:n_val]]


def multi_head_loss(
    logits: torch.Tensor, labels: torch.Tensor, heads: Sequence[int], label_smoothing: float = 0.0
) -> torch.Tensor:
    """The mean over heads of each head's cross-entropy."""
    parts = torch.split(logits, list(heads), dim=1)
    losses = [F.cross_entropy(p, labels[:, i], label_smoothing=label_smoothing) for i, p in enumerate(parts)]
    return torch.stack(losses).mean()


def head_accuracies(logits: torch.Tensor, labels: torch.Tensor, heads: Sequence[int]) -> list[float]:
    """Each head's accuracy."""
    parts = torch.split(logits, list(heads), dim=1)
    return [float((p.argmax(1) == labels[:, i]).float().mean()) for i, p in enumerate(parts)]


def save_backbone(model: TimeSformer, heads: dict[str, int], path: Path, validation: dict) -> None:
    """A pretrained network, ready for ``--init``."""
    torch.save(
        {
            "format": BACKBONE_FORMAT,
            "kind": BACKBONE_KIND,
            "config": model.cfg.to_dict(),
            "attributes": heads,
            "state_dict": model.state_dict(),
            "validation": validation,
        },
        path,
    )


def load_backbone(model: TimeSformer, path: Path) -> None:
    """Start ``model`` from a backbone file: every weight but the head's. The network's
    shape (all of its config but the class count) must be the backbone's."""
    path = Path(path)
    if not path.is_file():
        raise StageError(f"{path}: backbone file not found (--init)")
    try:
        saved = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # a torch file of another kind, or not one
        raise StageError(f"{path}: not a readable backbone file ({exc})") from exc
    if not isinstance(saved, dict) or saved.get("kind") != BACKBONE_KIND:
        raise StageError(f"{path}: not a backbone file (written by `mlmd train vcm --pretrain`)")
    theirs = VcmConfig.from_dict(saved["config"]).to_dict()
    ours = model.cfg.to_dict()
    differ = [k for k in ours if k != "num_classes" and ours[k] != theirs[k]]
    if differ:
        got = ", ".join(f"{k}: backbone {theirs[k]!r}, here {ours[k]!r}" for k in differ)
        raise StageError(f"{path}: the backbone's network differs ({got})")
    weights = {k: v for k, v in saved["state_dict"].items() if not k.startswith("head.")}
    missing, unexpected = model.load_state_dict(weights, strict=False)
    if unexpected or any(not k.startswith("head.") for k in missing):
        raise StageError(f"{path}: weights do not fit (missing {missing}, unexpected {unexpected})")


def backbone_record(path: Path) -> dict:
    """What a classifier started from: the backbone file's sha256 and, from the metrics
    of the run that wrote it (beside it), that run's command, data and validation."""
    path = Path(path)
    record: dict = {"file": str(path), "sha256": sha256(path)}
    metrics = path.parent / "metrics.json"
    if metrics.is_file():
        run = json.loads(metrics.read_text())
        for key in ("command", "data", "validation", "epochs_run", "best_epoch"):
            if key in run:
                record[key] = run[key]
    return record
