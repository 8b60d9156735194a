"""How alike two object crops look: a colour histogram and a small patch, compared.

Grounding an image of the prompt in the detected scene needs more than the class: a scene
may hold two squares, and the prompt means one of them. Task templates and predictors
both ground, so both use this one measure. Three cues, each in [0, 1]:

* hue-saturation histograms, intersected: robust to where the object sits in the crop and
  to a change of brightness between the demo and the scene;
* the crops shrunk to a small patch and correlated (normalised cross-correlation mapped
  to [0, 1]): tells apart objects of one colour by what lies on or around them;
* the mean colour, compared in Lab: tells grey from white, which hue and pattern cannot.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

#: the side of the small patch the crops are shrunk to (pixels)
PATCH = 16
#: weights of the histogram, patch and mean-colour cues
WEIGHTS = (0.4, 0.4, 0.2)
#: a mean-colour distance (Lab units) that halves the colour cue
COLOUR_SCALE = 20.0
#: objects of one class scoring closer than this may be twins seen in other light
#: (identical white containers score up to 0.05 apart between a dim demo and the scene)
LOOK_ALIKE = 0.08


@dataclass(frozen=True)
class Look:
    """The three cues of one crop, computed once (see :func:`look`)."""

    histogram: np.ndarray
    patch: np.ndarray
    mean_lab: np.ndarray


#: id of a crop -> (a weak reference to it, its look): a job's crops are compared with
#: many others (a task-6 prediction compared each container's crop a dozen times, 9 ms)
_looks: dict[int, tuple[weakref.ref, Look]] = {}


def look(crop: np.ndarray) -> Look:
    """The cues of a usable crop, kept while the crop lives: a crop is not changed after
    its detection (the scene's and the key frames' objects are frozen)."""
    key = id(crop)
    kept = _looks.get(key)
    if kept is not None and kept[0]() is crop:
        return kept[1]
    found = Look(_histogram(crop), _patch(crop), _mean_lab(crop))
    _looks[key] = (weakref.ref(crop, lambda _, key=key: _looks.pop(key, None)), found)
    return found


def _histogram(crop: np.ndarray) -> np.ndarray:
    import cv2

    hsv = cv2.cvtColor(np.ascontiguousarray(crop), cv2.COLOR_RGB2HSV)
    h = cv2.calcHist([hsv], [0, 1], None, [18, 8], [0, 180, 0, 256]).flatten()
    return h / (h.sum() + 1e-9)


def _patch(crop: np.ndarray) -> np.ndarray:
    import cv2

    small = cv2.resize(np.ascontiguousarray(crop), (PATCH, PATCH), interpolation=cv2.INTER_AREA)
    v = small.astype(np.float32).ravel()
    v -= v.mean()
    return v / (np.linalg.norm(v) + 1e-6)


def usable(crop: np.ndarray | None) -> bool:
    """Whether a crop can be compared: an RGB image of at least 2x2 pixels."""
    return crop is not None and crop.ndim == 3 and crop.shape[2] == 3 and min(crop.shape[:2]) >= 2


def similarity(a: np.ndarray | None, b: np.ndarray | None) -> float:
    """How alike crops ``a`` and ``b`` look, in [0, 1]; 1 for identical crops, 0 when either
    cannot be compared."""
    if not (usable(a) and usable(b)):
        return 0.0
    import cv2

    x, y = look(a), look(b)  # type: ignore[arg-type]
    hist = float(cv2.compareHist(x.histogram, y.histogram, cv2.HISTCMP_INTERSECT))
    ncc = float(np.dot(x.patch, y.patch))
    colour = 0.5 ** (float(np.linalg.norm(x.mean_lab - y.mean_lab)) / COLOUR_SCALE)
    wh, wp, wc = WEIGHTS
    return wh * hist + wp * (ncc + 1.0) / 2.0 + wc * colour


def _mean_lab(crop: np.ndarray) -> np.ndarray:
    import cv2

    lab = cv2.cvtColor(np.ascontiguousarray(crop).astype(np.float32) / 255.0, cv2.COLOR_RGB2Lab)
    return lab.reshape(-1, 3).mean(axis=0)
