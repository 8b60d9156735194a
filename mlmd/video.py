"""Decoding a demo once: the frames every stage reads, sampled at a fixed rate.

Decoding is the largest cost of reading a demo (every frame of an mp4v stream must be
decoded to reach the next, and seeking decodes from the previous key frame), and two
stages read the same demo: the classifier (a frame per uniform segment) and the key-frame
finder (the still moments). So the demo is walked once, with ``grab()`` for every frame
and ``retrieve()`` only for the samples, and the result is kept for the next stage of the
same job. A sample rate of 10 per second puts every wanted frame within 50 ms of a sample.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mlmd.components import StageError

SAMPLE_FPS = 10.0


@dataclass(frozen=True)
class DecodedDemo:
    """RGB frames of a demo at the sample rate: ``indices[k]`` is the frame ``frames[k]``."""

    path: Path
    fps: float
    frame_count: int
    indices: tuple[int, ...]
    frames: tuple[np.ndarray, ...]

    def nearest(self, index: int) -> np.ndarray:
        """The decoded frame nearest to frame ``index``."""
        k = int(np.argmin(np.abs(np.asarray(self.indices) - index)))
        return self.frames[k]

    def time_of(self, index: int) -> float:
        return index / self.fps


def decode(path: Path, sample_fps: float = SAMPLE_FPS) -> DecodedDemo:
    """Decode the demo at ``path`` at ``sample_fps``, its last frame included; the most
    recent demo is cached, so a job's stages decode it once."""
    path = Path(path)
    try:
        stamp = path.stat().st_mtime_ns
    except FileNotFoundError:
        raise StageError(f"{path}: the demo video is missing") from None
    return _decode(path, stamp, sample_fps)


@functools.lru_cache(maxsize=1)
def _decode(path: Path, stamp: int, sample_fps: float) -> DecodedDemo:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise StageError(f"{path}: cannot be opened as a video")
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0) or 30.0
    reported = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    step = max(1, round(fps / sample_fps))
    last = reported - 1  # the scene after the hand has left; the container's count, trusted
    indices: list[int] = []
    frames: list[np.ndarray] = []
    index = 0
    try:
        while cap.grab():
            if index % step == 0 or index == last:
                ok, bgr = cap.retrieve()
                if ok:
                    indices.append(index)
                    frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
            index += 1
    finally:
        cap.release()
    if len(frames) < 2:
        raise StageError(f"{path}: too short to read (fewer than 2 frames decoded)")
    return DecodedDemo(path, fps, index, tuple(indices), tuple(frames))
