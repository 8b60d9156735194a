"""How alike two object crops look: a colour histogram and a small patch, compared.

Grounding an image of the prompt in the detected scene needs more than the class: a scene
may hold two squares, and the prompt means one of them. Two cues, each in [0, 1]:

* hue-saturation histograms, intersected: robust to where the object sits in the crop and
  to a change of brightness between the demo and the scene;
* the crops shrunk to a small patch and correlated (normalised cross-correlation mapped
  to [0, 1]): tells apart objects of one colour by what lies on or around them.
"""

from __future__ import annotations

import numpy as np

#: the side of the small patch the crops are shrunk to (pixels)
PATCH = 16
#: weight of the histogram cue; the patch cue takes the rest
HISTOGRAM_WEIGHT = 0.5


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

    hist = float(cv2.compareHist(_histogram(a), _histogram(b), cv2.HISTCMP_INTERSECT))
    ncc = float(np.dot(_patch(a), _patch(b)))
    return HISTOGRAM_WEIGHT * hist + (1.0 - HISTOGRAM_WEIGHT) * (ncc + 1.0) / 2.0
