"""Key frames of a demonstration: the still moments where the scene can be read.

A demo is the operator's hand moving objects under the cell camera. The prompt needs the
scene at a few moments: before the hand enters (START), after it has left (END), and the
still moments in between where the arrangement has changed (PAUSE: task 4's positions,
the stops of task 6). The operator's protocol, as the paper's demos show it: start and
end with the hand out of view; at each demonstrated position let go and hold still.

Finding them needs no model: frames are sampled at a fixed rate whatever the video's
frame rate, shrunk and blurred, and the mean absolute difference between successive
samples is the motion. Runs of samples below a threshold set from the video's own noise
floor are still; a still run whose scene differs from the last key frame is a PAUSE.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mlmd.components import StageError
from mlmd.model import KeyFrameKind

SAMPLE_FPS = 10.0
SMALL = 96  # analysis size in pixels
MIN_STILL_S = 0.3
#: The motion threshold is this many times the video's noise floor (in grey levels)...
NOISE_FACTOR = 3.0
#: ...and never below this, so that a noiseless synthetic video is not all "moving".
MIN_THRESHOLD = 0.6
#: A still moment counts as a new arrangement when it differs from the last key frame by this much.
CHANGE_THRESHOLD = 1.5


@dataclass(frozen=True)
class StillMoment:
    """A key frame found in the video: frame index, time, kind and the full-size RGB image."""

    index: int
    time_s: float
    kind: KeyFrameKind
    rgb: np.ndarray


def _small(bgr: np.ndarray) -> np.ndarray:
    grey = cv2.cvtColor(cv2.resize(bgr, (SMALL, SMALL), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2GRAY)
    return cv2.GaussianBlur(grey.astype(np.float32), (5, 5), 0)


def sample_frames(video: Path, sample_fps: float = SAMPLE_FPS) -> tuple[list[int], list[np.ndarray], float]:
    """Decode every k-th frame (k from the video's frame rate): indices, BGR frames, fps."""
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise StageError(f"{video}: cannot be opened as a video")
    fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0) or 30.0
    step = max(1, round(fps / sample_fps))
    indices, frames = [], []
    index = 0
    try:
        while cap.grab():
            if index % step == 0:
                ok, frame = cap.retrieve()
                if ok:
                    indices.append(index)
                    frames.append(frame)
            index += 1
        if indices and indices[-1] != index - 1:  # always keep the very last frame
            cap.set(cv2.CAP_PROP_POS_FRAMES, index - 1)
            ok, frame = cap.read()
            if ok:
                indices.append(index - 1)
                frames.append(frame)
    finally:
        cap.release()
    if len(frames) < 2:
        raise StageError(f"{video}: too short to read (fewer than 2 frames)")
    return indices, frames, fps


def still_runs(motion: np.ndarray, threshold: float, min_len: int) -> list[tuple[int, int]]:
    """[start, end) runs of samples whose motion is below ``threshold``, at least ``min_len`` long.

    ``motion[i]`` is the change from sample i-1 to sample i (``motion[0]`` is 0).
    """
    runs, start = [], None
    for i, m in enumerate(motion):
        if m < threshold and start is None:
            start = i
        elif m >= threshold and start is not None:
            if i - start >= min_len:
                runs.append((start, i))
            start = None
    if start is not None and len(motion) - start >= min_len:
        runs.append((start, len(motion)))
    return runs


def find_key_frames(video: Path, sample_fps: float = SAMPLE_FPS) -> list[StillMoment]:
    """START, the PAUSEs in order, and END of a demo video."""
    indices, frames, fps = sample_frames(video, sample_fps)
    small = [_small(f) for f in frames]
    motion = np.array([0.0] + [float(np.mean(np.abs(b - a))) for a, b in itertools.pairwise(small)])
    noise = float(np.percentile(motion[1:], 10)) if len(motion) > 2 else 0.0
    threshold = max(MIN_THRESHOLD, NOISE_FACTOR * noise)
    min_len = max(2, round(MIN_STILL_S * sample_fps))

    def moment(i: int, kind: KeyFrameKind) -> StillMoment:
        return StillMoment(indices[i], indices[i] / fps, kind, cv2.cvtColor(frames[i], cv2.COLOR_BGR2RGB))

    moments = [moment(0, KeyFrameKind.START)]
    last = small[0]
    for start, stop in still_runs(motion, threshold, min_len):
        middle = (start + stop - 1) // 2
        if start == 0 or stop == len(small):
            continue  # the opening and closing stills are START and END
        differs = float(np.mean(np.abs(small[middle] - last)))
        if differs >= CHANGE_THRESHOLD:
            moments.append(moment(middle, KeyFrameKind.PAUSE))
            last = small[middle]
    moments.append(moment(len(frames) - 1, KeyFrameKind.END))
    return moments
