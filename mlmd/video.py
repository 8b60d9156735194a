"""Decoding a demo once: the frames every stage reads, sampled at a fixed step.

Decoding is the largest cost of reading a demo (every frame of an mp4v stream must be
decoded to reach the next, and seeking decodes from the previous key frame), and two
stages read the same demo: the classifier (a frame per uniform segment) and the key-frame
finder (the still moments). So the demo is walked once and the result is kept for the next
stage of the same job. The samples are every ``step``-th frame, ``step`` the whole number
nearest the video's rate over ``SAMPLE_FPS``; so the true rate is the video's rate over the
step (:attr:`DecodedDemo.sample_fps`: 7.5 a second at 15 fps, 12.5 at 25), and every
frame lies within 67 ms of a sample.

The decoder is FFmpeg's, through PyAV: the same library OpenCV's ``VideoCapture`` decodes
with, but PyAV hands over the decoded picture's planes. Most samples are read in grey (the
motion), a few in colour (key frames, the classifier's clip), so grey is the picture's own
luma plane and only a sample asked for in colour is converted, to exactly the pixels
``VideoCapture`` returns. Converting every sample, as ``VideoCapture`` must, cost a 640 px
demo 0.6 ms a sample: more than its decoding.

On a machine of two cores or more the demo is decoded in two halves at once, each by its
own decoder, and the halves are checked to join exactly (else it is decoded in one pass).
"""

from __future__ import annotations

import functools
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import av
import cv2
import numpy as np

from mlmd.components import StageError

SAMPLE_FPS = 10.0
#: held while a demo is decoded: a second caller waits for it and takes it from the cache
_decoding = threading.Lock()
#: 8-bit pixel formats whose first plane is the luma, full range where named ``yuvj``
_LUMA_FIRST = {"yuv420p", "yuvj420p", "yuv422p", "yuvj422p", "yuv444p", "yuvj444p", "nv12", "nv21"}


@dataclass(frozen=True)
class DecodedDemo:
    """The samples of a demo, every ``step``-th frame and the last: ``indices[k]`` is the
    frame of ``pictures[k]`` (decoded pictures, PyAV frames). Stages read them in grey
    (:meth:`luma`, the picture's own) or in colour (:meth:`bgr`, :meth:`rgb`, converted
    where asked and kept)."""

    path: Path
    fps: float
    frame_count: int
    step: int
    indices: tuple[int, ...]
    pictures: tuple[Any, ...]
    _colour: dict[int, np.ndarray] = field(default_factory=dict, compare=False, repr=False)
    #: one picture's conversion at a time (a picture's converter is its own)
    _converting: threading.Lock = field(default_factory=threading.Lock, compare=False, repr=False)

    @property
    def samples(self) -> int:
        return len(self.indices)

    @property
    def sample_fps(self) -> float:
        """Samples a second: the video's rate over the step (the last sample aside)."""
        return self.fps / self.step

    def bgr(self, k: int) -> np.ndarray:
        """Sample ``k`` in BGR, the pixels OpenCV's ``VideoCapture`` gives for that frame
        (kept: read-only, copy to change it)."""
        k = range(self.samples)[k]
        with self._converting:
            if k not in self._colour:
                image = self.pictures[k].to_ndarray(format="bgr24")
                image.flags.writeable = False
                self._colour[k] = image
            return self._colour[k]

    def rgb(self, k: int) -> np.ndarray:
        """Sample ``k`` in RGB (a new array)."""
        return cv2.cvtColor(self.bgr(k), cv2.COLOR_BGR2RGB)

    def luma(self, k: int) -> np.ndarray:
        """Sample ``k``'s luma plane as decoded (uint8, the picture's size; a view): grey
        levels in :attr:`luma_range`."""
        picture = self.pictures[k]
        if picture.format.name not in _LUMA_FIRST:
            return cv2.cvtColor(self.bgr(k), cv2.COLOR_BGR2GRAY)
        plane = picture.planes[0]
        rows = np.frombuffer(plane, np.uint8).reshape(plane.height, plane.line_size)
        return rows[:, : plane.width]

    @property
    def luma_range(self) -> tuple[float, float]:
        """The luma levels of black and white: video's 16-235 unless the pictures are full
        range (``yuvj``, or not YUV and so converted to grey here)."""
        name = self.pictures[0].format.name
        return (16.0, 235.0) if name in _LUMA_FIRST and not name.startswith("yuvj") else (0.0, 255.0)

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
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise StageError(f"{path}: has no video stream")
            stream = container.streams.video[0]
            fps = _rate(stream)
            reported = int(stream.frames or 0)
    except (av.FFmpegError, OSError) as error:
        raise StageError(f"{path}: cannot be opened as a video ({error})") from None
    step = max(1, round(fps / sample_fps))
    starts = _part_starts(reported, step)
    read = _read_in_parts(path, starts, step, reported) if len(starts) > 1 else None
    if read is None:
        read = _read(path, 0, None, step)
    if len(read.pictures) < 2:
        raise StageError(f"{path}: too short to read (fewer than 2 frames decoded)")
    return DecodedDemo(path, fps, read.end, step, tuple(read.indices), tuple(read.pictures))


def _rate(stream: Any) -> float:
    """A video stream's frame rate as its container gives it (30 where it gives none)."""
    return float(stream.average_rate or stream.guessed_rate or 0.0) or 30.0


def _part_starts(reported: int, step: int) -> list[int]:
    """First frames of the parts a video of ``reported`` frames is decoded in: multiples
    of ``step``, so that each part's first frame is a sample."""
    parts = min(DECODE_PARTS, os.cpu_count() or 1, max(1, reported // MIN_PART_FRAMES))
    return [round(reported * j / parts / step) * step for j in range(parts)]


@dataclass
class _Part:
    indices: list[int]
    pictures: list[Any]
    end: int  # the index after the last frame decoded
    next_picture: Any = None  # the frame at ``stop``, to check the next part by


class _Clock:
    """A stream's frame index of a decoded picture: its time at the nominal rate (so a part
    decoded after a seek counts as one pass does), or the count where a picture has none."""

    def __init__(self, stream: Any) -> None:
        self.origin = stream.start_time or 0
        self.frames_per_tick = float(stream.time_base or 0.0) * _rate(stream)
        self.counted = -1

    def index(self, picture: Any) -> int:
        self.counted += 1
        if picture.pts is None or not self.frames_per_tick:
            return self.counted
        return round((picture.pts - self.origin) * self.frames_per_tick)

    def tick_of(self, index: int) -> int:
        return self.origin + round(index / self.frames_per_tick)


def _read(path: Path, start: int, stop: int | None, step: int) -> _Part:
    """Frames ``start`` .. ``stop`` (exclusive; None: to the end) of a video: the samples
    (every ``step``-th frame, and to the end also the last), and with a ``stop`` the frame
    there. A picture that cannot be decoded ends the part, as the end of the file would."""
    part = _Part([], [], start)
    try:
        container = av.open(str(path))
    except (av.FFmpegError, OSError):
        return part  # opened a moment ago: what could be read of it is nothing now
    with container:
        stream = container.streams.video[0]
        clock = _Clock(stream)
        if start and not (clock.frames_per_tick and _seek(container, stream, clock.tick_of(start))):
            return part
        last = None  # the latest frame that was not a sample: the demo's last, if it ends here
        try:
            for picture in container.decode(stream):
                i = clock.index(picture)
                if i < part.end:
                    continue  # before the part (decoded from the key frame before it) or a repeat
                if stop is not None and i >= stop:
                    part.next_picture = picture if i == stop else None
                    break
                if i % step == 0:
                    part.indices.append(i)
                    part.pictures.append(picture)
                    last = None
                else:
                    last = (i, picture)
                part.end = i + 1
        except av.FFmpegError:
            pass
    if stop is None and last is not None:
        part.indices.append(last[0])
        part.pictures.append(last[1])
    return part


def _seek(container: Any, stream: Any, tick: int) -> bool:
    """Go to the key frame at or before ``tick`` (stream time)."""
    try:
        container.seek(tick, stream=stream, backward=True)
    except av.FFmpegError:
        return False
    return True


def _read_in_parts(path: Path, starts: list[int], step: int, reported: int) -> _Part | None:
    """The video of ``reported`` frames decoded in parts side by side, one decoder thread
    each (mp4v decoding does not use a second core by itself: 80 ms against 140 for a
    10 s demo). None, and the caller decodes it in one, unless the parts join exactly: the
    frame after each part is the next part's first, and the last part ends at the
    reported count (a seek that lands a few frames off shifts the count)."""
    stops: list[int | None] = [*starts[1:], None]
    with ThreadPoolExecutor(len(starts), thread_name_prefix="decode") as pool:
        parts = list(pool.map(lambda a, b: _read(path, a, b, step), starts, stops))
    if parts[-1].end != reported:
        return None
    for part, after, stop in zip(parts, parts[1:], stops, strict=False):
        joined = part.end == stop and part.next_picture is not None and after.indices[:1] == [stop]
        if not joined or not _same_picture(part.next_picture, after.pictures[0]):
            return None
    return _Part([i for p in parts for i in p.indices], [f for p in parts for f in p.pictures], parts[-1].end)


def _same_picture(a: Any, b: Any) -> bool:
    """Whether two decoded pictures hold the same pixels (every plane, byte for byte)."""
    return len(a.planes) == len(b.planes) and all(
        bytes(x) == bytes(y) for x, y in zip(a.planes, b.planes, strict=True)
    )
