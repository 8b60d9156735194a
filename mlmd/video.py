"""Decoding a demo once: the frames every stage reads, sampled at a fixed rate.

Decoding is the largest cost of reading a demo (every frame of an mp4v stream must be
decoded to reach the next, and seeking decodes from the previous key frame), and two
stages read the same demo: the classifier (a frame per uniform segment) and the key-frame
finder (the still moments). So the demo is walked once, with ``grab()`` for every frame
and ``retrieve()`` only for the samples, and the result is kept for the next stage of the
same job. A sample rate of 10 per second puts every wanted frame within 50 ms of a sample.
On a machine of two cores or more the demo is decoded in two halves at once, each by its
own decoder, and the halves are checked to join exactly (else it is decoded in one pass).
"""

from __future__ import annotations

import functools
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mlmd.components import StageError

SAMPLE_FPS = 10.0
#: held while a demo is decoded: a second caller waits for it and takes it from the cache
_decoding = threading.Lock()


@dataclass(frozen=True)
class DecodedDemo:
    """The frames of a demo at the sample rate, as the decoder gives them (BGR):
    ``indices[k]`` is the frame ``bgr[k]``. Stages read a few of them in colour
    (:meth:`rgb`) and the rest in grey, so the colour order is swapped only where read."""

    path: Path
    fps: float
    frame_count: int
    indices: tuple[int, ...]
    bgr: tuple[np.ndarray, ...]

    def rgb(self, k: int) -> np.ndarray:
        """Sample ``k`` in RGB (a new array)."""
        return cv2.cvtColor(self.bgr[k], cv2.COLOR_BGR2RGB)

    def nearest_sample(self, index: int) -> int:
        """The sample nearest to frame ``index``."""
        return int(np.argmin(np.abs(np.asarray(self.indices) - index)))

    def nearest(self, index: int) -> np.ndarray:
        """The decoded frame nearest to frame ``index``, in RGB."""
        return self.rgb(self.nearest_sample(index))

    def time_of(self, index: int) -> float:
        return index / self.fps


def decode(path: Path, sample_fps: float = SAMPLE_FPS) -> DecodedDemo:
    """Decode the demo at ``path`` at ``sample_fps``, its last frame included; the most
    recent demo is cached, so a job's stages decode it once, and a caller on another
    thread waits for a decode under way rather than starting its own."""
    path = Path(path)
    try:
        stamp = path.stat().st_mtime_ns
    except FileNotFoundError:
        raise StageError(f"{path}: the demo video is missing") from None
    with _decoding:
        return _decode(path, stamp, sample_fps)


def forget_decoded() -> None:
    """Drop the cached demo, so that the next :func:`decode` decodes again (timing runs)."""
    with _decoding:
        _decode.cache_clear()


#: a demo is decoded in at most this many contiguous parts at once, one core each
DECODE_PARTS = 2
#: ...each at least this many frames long (seeking to a part costs up to a GOP of frames)
MIN_PART_FRAMES = 60


@functools.lru_cache(maxsize=1)
def _decode(path: Path, stamp: int, sample_fps: float) -> DecodedDemo:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise StageError(f"{path}: cannot be opened as a video")
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0) or 30.0
    reported = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    cap.release()
    step = max(1, round(fps / sample_fps))
    last = reported - 1  # the scene after the hand has left; the container's count, trusted
    starts = _part_starts(reported, step)
    read = _read_in_parts(path, starts, step, reported) if len(starts) > 1 else None
    if read is None:
        read = _read(path, 0, None, step, last, None)
    if len(read.frames) < 2:
        raise StageError(f"{path}: too short to read (fewer than 2 frames decoded)")
    return DecodedDemo(path, fps, read.end, tuple(read.indices), tuple(read.frames))


def _part_starts(reported: int, step: int) -> list[int]:
    """First frames of the parts a video of ``reported`` frames is decoded in: multiples
    of ``step``, so that each part's first frame is a sample."""
    parts = min(DECODE_PARTS, os.cpu_count() or 1, max(1, reported // MIN_PART_FRAMES))
    return [round(reported * j / parts / step) * step for j in range(parts)]


@dataclass
class _Part:
    indices: list[int]
    frames: list[np.ndarray]
    end: int  # the index after the last frame grabbed
    next_frame: np.ndarray | None = None  # the frame at ``stop``, to check the next part by


def _read(path: Path, start: int, stop: int | None, step: int, last: int, threads: int | None) -> _Part:
    """Frames ``start`` .. ``stop`` (exclusive; None: to the end) of a video, the samples
    retrieved (BGR); with a ``stop``, also the frame there."""
    params = [cv2.CAP_PROP_N_THREADS, threads] if threads else []
    cap = cv2.VideoCapture(str(path), cv2.CAP_ANY, params)
    part = _Part([], [], start)
    try:
        if start and not _seek(cap, start):
            return part
        while (stop is None or part.end <= stop) and cap.grab():
            i = part.end
            wanted = i % step == 0 or i == last
            if i == stop or wanted:
                ok, bgr = cap.retrieve()
                if ok and i == stop:
                    part.next_frame = bgr
                    break
                if ok:
                    part.indices.append(i)
                    part.frames.append(bgr)
            part.end += 1
    finally:
        cap.release()
    return part


def _seek(cap: cv2.VideoCapture, index: int) -> bool:
    return bool(cap.set(cv2.CAP_PROP_POS_FRAMES, index))


def _read_in_parts(path: Path, starts: list[int], step: int, reported: int) -> _Part | None:
    """The video of ``reported`` frames decoded in parts side by side, one decoder thread
    each (mp4v decoding does not use a second core by itself: 80 ms against 140 for a
    10 s demo). None, and the caller decodes it in one, unless the parts join exactly: the
    frame after each part is the next part's first, and the last part ends at the
    reported count (a seek that lands a few frames off shifts the count)."""
    stops: list[int | None] = [*starts[1:], None]
    last = reported - 1
    with ThreadPoolExecutor(len(starts), thread_name_prefix="decode") as pool:
        parts = list(pool.map(lambda a, b: _read(path, a, b, step, last, 1), starts, stops))
    if parts[-1].end != reported:
        return None
    for part, after, stop in zip(parts, parts[1:], stops, strict=False):
        joined = part.end == stop and part.next_frame is not None and after.indices[:1] == [stop]
        if not joined or not np.array_equal(part.next_frame, after.frames[0]):
            return None
    return _Part([i for p in parts for i in p.indices], [f for p in parts for f in p.frames], parts[-1].end)
