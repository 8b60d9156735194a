"""Toy videos for tests and smoke runs: a coloured blob whose motion differs per class.

Not demos: five motion patterns (right, down, circle, back-and-forth, two blobs) that a
working video classifier must tell apart only from the frames' order and content.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import cv2
import numpy as np

from mlmd.model import VIDEO_TYPES


def _centre(kind: int, u: float, size: int) -> list[tuple[float, float]]:
    s = size
    if kind == 0:
        return [(0.15 * s + 0.7 * s * u, 0.5 * s)]
    if kind == 1:
        return [(0.5 * s, 0.15 * s + 0.7 * s * u)]
    if kind == 2:
        return [
            (0.5 * s + 0.3 * s * math.cos(2 * math.pi * u), 0.5 * s + 0.3 * s * math.sin(2 * math.pi * u))
        ]
    if kind == 3:
        return [(0.5 * s + 0.35 * s * math.sin(4 * math.pi * u), 0.3 * s)]
    return [(0.2 * s + 0.6 * s * u, 0.3 * s), (0.8 * s - 0.6 * s * u, 0.7 * s)]


def write_toy_video(
    path: Path, kind: int, seed: int, frames: int = 24, size: int = 64, fps: float = 12.0, dim: bool = False
) -> None:
    """One toy video of class ``kind`` (0..4) as mp4v."""
    rng = np.random.default_rng(seed)
    colour = tuple(int(c) for c in rng.integers(120, 256, 3))
    gain = 0.35 if dim else 1.0
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (size, size))
    if not writer.isOpened():
        raise RuntimeError(f"{path}: OpenCV cannot write mp4v here")
    background = rng.integers(30, 80, (size, size, 3)).astype(np.float32)
    for i in range(frames):
        frame = background.copy()
        for cx, cy in _centre(kind, i / max(1, frames - 1), size):
            cv2.circle(frame, (int(cx), int(cy)), max(3, size // 10), colour, -1)
        frame = frame * gain + rng.normal(0, 2 + 4 * dim, frame.shape)
        writer.write(np.clip(frame, 0, 255).astype(np.uint8))
    writer.release()


def write_toy_dataset(root: Path, per_type: int, seed: int = 0, **kw) -> Path:
    """``per_type`` toy videos of each video type in folder-per-class layout, with a
    manifest.csv (alternating bright and dim)."""
    root = Path(root)
    rows = []
    for k, vt in enumerate(VIDEO_TYPES):
        (root / vt).mkdir(parents=True, exist_ok=True)
        for i in range(per_type):
            light = ("bright", "dim")[i % 2]
            rel = f"{vt}/toy_{i:03d}.mp4"
            write_toy_video(root / rel, k, seed * 1000 + k * 100 + i, dim=light == "dim", **kw)
            rows.append({"path": rel, "video_type": vt, "lighting": light, "split": "train"})
    with (root / "manifest.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["path", "video_type", "lighting", "split"])
        w.writeheader()
        w.writerows(rows)
    return root
