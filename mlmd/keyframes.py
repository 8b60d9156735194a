"""Key frames of a demonstration: the still moments where the scene can be read.

A demo is the operator's hand moving objects under the cell camera. The prompt needs the
scene at a few moments: before the hand enters (START), after it has left (END), and the
still moments in between where the arrangement has changed (PAUSE: task 4's positions,
the stops of task 6). The operator's protocol, as the paper's demos show it: start and
end with the hand out of view; at each demonstrated position let go and hold still.

Finding them needs no model: frames are sampled about 10 a second whatever the video's
frame rate (:mod:`mlmd.video` decodes a demo once for all stages), their luma shrunk and
blurred, and the mean absolute difference between successive samples is the motion. Runs
of samples below a threshold set from the video's own noise floor, ``MIN_STILL_S`` or
longer at the demo's true sample rate, are still; a still run whose scene differs from the
last key frame is a PAUSE.
"""

from __future__ import annotations

import itertools
import threading
import weakref
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mlmd.model import KeyFrameKind
from mlmd.video import DecodedDemo, decode

SMALL = 96  # analysis size in pixels
MIN_STILL_S = 0.3
#: The motion threshold is this many times the video's noise floor (in grey levels)...
NOISE_FACTOR = 3.0
#: ...and never below this, so that a noiseless synthetic video is not all "moving".
MIN_THRESHOLD = 0.6
#: A still moment is a new arrangement when this fraction of its pixels differs from the last
#: key frame by more than CHANGE_CONTRAST of the frame's own grey range (a local measure, so
#: small objects count; relative, so that it holds in dim light as in bright).
CHANGE_FRACTION = 0.002
CHANGE_CONTRAST = 0.12
MIN_CHANGE_LEVEL = 4.0


@dataclass(frozen=True)
class StillMoment:
    """A key frame found in the video: frame index, time, kind and the full-size RGB image."""

    index: int
    time_s: float
    kind: KeyFrameKind
    rgb: np.ndarray


def _small(luma: np.ndarray, luma_range: tuple[float, float]) -> np.ndarray:
    """A sample's luma plane shrunk, blurred and put in grey levels 0-255 (video luma runs
    16-235: scaled on the small frame, where it costs nothing)."""
    black, white = luma_range
    small = shrink(luma, SMALL).astype(np.float32)
    if (black, white) != (0.0, 255.0):
        small = (small - black) * (255.0 / (white - black))
    return cv2.GaussianBlur(small, (5, 5), 0)


def shrink(image: np.ndarray, size: int) -> np.ndarray:
    """``image`` as a ``size`` square: a Gaussian pyramid halves it without aliasing while
    it is at least twice as large, then an area resize."""
    return shrink_each(image, (size,))[size]


def shrink_each(image: np.ndarray, sizes: Sequence[int]) -> dict[int, np.ndarray]:
    """:func:`shrink` to each of ``sizes``, down one pyramid (largest first, each halving
    done once): the same squares as shrunk apart."""
    out = {}
    for size in sorted(set(sizes), reverse=True):
        while min(image.shape[:2]) >= 2 * size:
            image = cv2.pyrDown(image)
        out[size] = cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)
    return out


def changed(a: np.ndarray, b: np.ndarray) -> float:
    """The fraction of pixels that differ between two shrunk frames, relative to their contrast."""
    return float(np.mean(np.abs(a - b) > change_level(a)))


def change_level(frame: np.ndarray) -> float:
    """The grey difference that counts as a change in a shrunk frame: a share of its own
    contrast, and never below ``MIN_CHANGE_LEVEL``."""
    return max(MIN_CHANGE_LEVEL, contrast_share(frame))


def contrast_share(frame: np.ndarray) -> float:
    """``CHANGE_CONTRAST`` of a grey frame's range (its 1st to 99th percentile)."""
    low, high = np.percentile(frame, (1, 99))
    return CHANGE_CONTRAST * float(high - low)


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


@dataclass(frozen=True)
class DemoMotion:
    """What the shrunk samples of a demo say about its motion: each sample's change from
    the one before (``motion[0]`` is 0), the stillness threshold set from the video's own
    noise floor, and the samples in the middle of the still moments that show a new
    arrangement (the PAUSEs); ``sample_fps`` converts sample counts to seconds."""

    small: tuple[np.ndarray, ...]
    motion: np.ndarray
    threshold: float
    pauses: tuple[int, ...]
    sample_fps: float


def demo_motion(demo: DecodedDemo) -> DemoMotion:
    """The motion of a decoded demo; the most recent one is kept, since two stages of a
    job read it (the key-frame finder and the classifier), perhaps on two threads: the
    second waits for the first rather than shrinking every sample again."""
    with _motion_lock:
        if _motion_cache and _motion_cache[0]() is demo:
            return _motion_cache[1]
        found = _motion(demo)
        _motion_cache[:] = [weakref.ref(demo), found]
        return found


_motion_lock = threading.Lock()
#: [a weak reference to the decoded demo (its frames are the decoder cache's to keep), its motion]
_motion_cache: list = []


def _motion(demo: DecodedDemo) -> DemoMotion:
    small = tuple(_small(demo.luma(k), demo.luma_range) for k in range(demo.samples))
    motion = np.array([0.0] + [float(np.mean(np.abs(b - a))) for a, b in itertools.pairwise(small)])
    noise = float(np.percentile(motion[1:], 10)) if len(motion) > 2 else 0.0
    threshold = max(MIN_THRESHOLD, NOISE_FACTOR * noise)
    min_len = max(2, round(MIN_STILL_S * demo.sample_fps))
    pauses = []
    last = small[0]
    for start, stop in still_runs(motion, threshold, min_len):
        if start == 0 or stop == len(small):
            continue  # the opening and closing stills are START and END
        middle = (start + stop - 1) // 2
        if changed(small[middle], last) >= CHANGE_FRACTION:
            pauses.append(middle)
            last = small[middle]
    return DemoMotion(small, motion, threshold, tuple(pauses), demo.sample_fps)


def find_key_frames(video: Path) -> list[StillMoment]:
    """START, the PAUSEs in order, and END of a demo video."""
    demo = decode(video)
    found = demo_motion(demo)

    def moment(k: int, kind: KeyFrameKind) -> StillMoment:
        return StillMoment(demo.indices[k], demo.time_of(demo.indices[k]), kind, demo.rgb(k))

    pauses = [moment(k, KeyFrameKind.PAUSE) for k in found.pauses]
    return [moment(0, KeyFrameKind.START), *pauses, moment(len(found.small) - 1, KeyFrameKind.END)]
