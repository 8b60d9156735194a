"""Frames in: uniform-segment sampling, OpenCV decoding, letterboxing, normalisation.

Sampling follows TSN/TimeSformer practice: the whole demo is cut into ``frames`` equal
segments, whatever its length and frame rate; at test time the middle frame of each
segment is taken, in training a random frame within each. Decoding walks the stream with
``grab()`` and converts only the wanted frames (``retrieve()``), which measured faster
than seeking on mp4v (seeking decodes from the previous key frame for every frame).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from mlmd.components import StageError


def segment_edges(
    frame_count: int, segments: int, start: float = 0.0, end: float | None = None
) -> np.ndarray:
    """Boundaries of ``segments`` equal segments over frames [start, end) (floats)."""
    if frame_count <= 0:
        raise ValueError(f"frame_count must be positive, got {frame_count}")
    if segments <= 0:
        raise ValueError(f"segments must be positive, got {segments}")
    stop = float(frame_count) if end is None else end
    return np.linspace(start, stop, segments + 1)


def sample_indices(
    frame_count: int,
    segments: int,
    rng: np.random.Generator | None = None,
    span: tuple[float, float] = (0.0, 1.0),
    ends: bool = False,
) -> np.ndarray:
    """One frame index per uniform segment: the middle one, or a random one when ``rng``.

    ``span`` restricts the segments to a fraction of the video (a temporal crop used for
    augmentation). ``ends`` takes the video's very first and last frames for the first and
    last segments: the scene before the hand enters and after it has left, which a model
    with ``ends`` difference channels compares every frame with. Short videos repeat
    frames rather than fail.
    """
    a, b = span
    if not 0.0 <= a < b <= 1.0:
        raise ValueError(f"span must satisfy 0 <= start < end <= 1, got {span}")
    edges = segment_edges(frame_count, segments, a * frame_count, b * frame_count)
    lo, hi = edges[:-1], edges[1:]
    pos = (lo + hi) / 2.0 if rng is None else rng.uniform(lo, hi)
    return pin_ends(np.clip(np.floor(pos), 0, frame_count - 1).astype(np.int64), frame_count, ends)


def pin_ends(indices: np.ndarray, frame_count: int, ends: bool) -> np.ndarray:
    """``indices`` with the first and last replaced by the video's first and last frame."""
    if ends and len(indices) >= 2:
        indices = indices.copy()
        indices[0], indices[-1] = 0, frame_count - 1
    return indices


def letterbox(image: np.ndarray, size: int) -> np.ndarray:
    """Scale ``image`` to fit a ``size`` square keeping its aspect ratio, pad with black."""
    # A frame of twice the size or more is first halved (area-averaged 2x2, OpenCV's fast
    # path) until it is not: the area resize by a factor that is not whole is several
    # times slower (a 640 px RGB demo frame to 224 px: 3.8 ms direct, 1.3 ms halved
    # first, a mean difference of 0.2 grey levels).
    while max(image.shape[:2]) >= 2 * size and min(image.shape[:2]) >= 2:
        h, w = image.shape[:2]
        image = cv2.resize(image, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    h, w = image.shape[:2]
    scale = size / max(h, w)
    nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
    interp = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    resized = cv2.resize(image, (nw, nh), interpolation=interp)
    if (nh, nw) == (size, size):
        return resized
    out = np.zeros((size, size, image.shape[2]), dtype=image.dtype)
    top, left = (size - nh) // 2, (size - nw) // 2
    out[top : top + nh, left : left + nw] = resized
    return out


def probe(path: Path) -> tuple[int, float]:
    """(frame count, fps) of a video as its container reports them."""
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise StageError(f"{path}: cannot be opened as a video")
        return int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0), float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
    finally:
        cap.release()


def read_frames(path: Path, indices: np.ndarray, size: int) -> np.ndarray:
    """Decode the frames at ``indices`` (any order, repeats allowed), letterboxed to
    ``size``: RGB uint8 of shape (len(indices), size, size, 3).

    Containers sometimes report more frames than they hold; a wanted frame past the real
    end is replaced by the last frame decoded.
    """
    path = Path(path)
    wanted = np.asarray(indices, dtype=np.int64)
    if wanted.size == 0:
        raise ValueError("no frame indices to read")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise StageError(f"{path}: cannot be opened as a video")
    got: dict[int, np.ndarray] = {}
    last_frame: np.ndarray | None = None
    try:
        targets = set(int(i) for i in wanted)
        last = max(targets)
        i = 0
        while i <= last:
            if not cap.grab():
                break
            if i in targets:
                ok, bgr = cap.retrieve()
                if not ok:
                    break
                last_frame = letterbox(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), size)
                got[i] = last_frame
            i += 1
    finally:
        cap.release()
    if last_frame is None:
        raise StageError(f"{path}: no frame could be decoded (wanted frames {wanted.min()}..{wanted.max()})")
    out = np.empty((wanted.size, size, size, 3), dtype=np.uint8)
    for k, idx in enumerate(wanted):
        # past the real end: the last good frame; a gap before it: the nearest earlier one
        frame = got.get(int(idx))
        if frame is None:
            earlier = [j for j in got if j <= idx]
            frame = got[max(earlier)] if earlier else got[min(got)]
        out[k] = frame
    return out


def load_clip(path: Path, frames: int, size: int) -> np.ndarray:
    """The test-time clip of a video: the middle frame of each of ``frames`` segments."""
    count, _ = probe(path)
    if count <= 0:
        raise StageError(f"{path}: reports no frames")
    return read_frames(path, sample_indices(count, frames), size)


def normalise(clip: np.ndarray, mode: str = "clip") -> np.ndarray:
    """uint8 (T, H, W, 3) -> float32 (T, 3, H, W) ready for the network.

    ``clip``: per clip and channel, subtract the mean and divide by the standard
    deviation, so a dim or tinted video looks like a bright one up to noise.
    ``fixed``: scale to [0, 1] and centre at 0.5 (for comparison).
    """
    if mode == "clip":
        # the statistics from the uint8 pixels, then one scale and shift per channel: a
        # third of a job's CLASSIFY went to doing this in float arrays (25 ms against 4)
        t, h, w, c = clip.shape
        mean, std = cv2.meanStdDev(np.ascontiguousarray(clip).reshape(t * h, w, c))
        std = np.maximum(std.ravel() / 255.0, 1e-3)
        scale = 1.0 / (255.0 * std)
        offset = mean.ravel() / 255.0 / std
    elif mode == "fixed":
        scale, offset = np.full(clip.shape[-1], 1.0 / (255.0 * 0.25)), np.full(clip.shape[-1], 2.0)
    else:
        raise ValueError(f"normalisation must be 'clip' or 'fixed', got {mode!r}")
    x = np.ascontiguousarray(clip.transpose(0, 3, 1, 2), dtype=np.float32)
    x *= scale.astype(np.float32)[None, :, None, None]
    x -= offset.astype(np.float32)[None, :, None, None]
    return x
