"""Classification reports: confusion matrices, per-class recall, a confusion-matrix PNG."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np


def confusion_matrix(labels: np.ndarray, pred: np.ndarray, classes: int) -> np.ndarray:
    """Counts: rows are true classes, columns predicted ones."""
    m = np.zeros((classes, classes), dtype=np.int64)
    for t, p in zip(np.asarray(labels), np.asarray(pred), strict=True):
        m[int(t), int(p)] += 1
    return m


def per_class_recall(labels: np.ndarray, pred: np.ndarray, names: Sequence[str]) -> dict[str, float | None]:
    """Recall of each class (None for a class with no examples)."""
    labels, pred = np.asarray(labels), np.asarray(pred)
    out: dict[str, float | None] = {}
    for i, name in enumerate(names):
        m = labels == i
        out[name] = float((pred[m] == i).mean()) if m.any() else None
    return out


def write_confusion_png(path: Path, matrix: np.ndarray, names: Sequence[str], title: str = "") -> None:
    """Draw the matrix as a heat map with counts, rows true and columns predicted."""
    k = len(names)
    cell, left, top = 70, 190, 60 + (20 if title else 0)
    img = np.full((top + k * cell + 170, left + k * cell + 20, 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    if title:
        cv2.putText(img, title, (10, 24), font, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "true \\ predicted", (10, top - 20), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    rows = matrix.sum(axis=1, keepdims=True).clip(min=1)
    share = matrix / rows
    for i in range(k):
        cv2.putText(
            img, names[i][:22], (8, top + i * cell + cell // 2 + 5), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA
        )
        for j in range(k):
            shade = int(255 - 200 * share[i, j])
            x0, y0 = left + j * cell, top + i * cell
            cv2.rectangle(img, (x0, y0), (x0 + cell, y0 + cell), (255, shade, shade), -1)
            cv2.rectangle(img, (x0, y0), (x0 + cell, y0 + cell), (120, 120, 120), 1)
            colour = (255, 255, 255) if share[i, j] > 0.6 else (0, 0, 0)
            cv2.putText(img, str(int(matrix[i, j])), (x0 + 22, y0 + 42), font, 0.6, colour, 1, cv2.LINE_AA)
    # column names written vertically below the grid
    for j in range(k):
        label = np.full((24, 165, 3), 255, np.uint8)
        cv2.putText(label, names[j][:22], (2, 17), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        rot = cv2.rotate(label, cv2.ROTATE_90_CLOCKWISE)
        y0, x0 = top + k * cell + 4, left + j * cell + (cell - 24) // 2
        img[y0 : y0 + rot.shape[0], x0 : x0 + rot.shape[1]] = rot
    if not cv2.imwrite(str(path), img):
        raise OSError(f"{path}: could not write the confusion matrix image")
