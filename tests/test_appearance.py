"""Crop appearance: the cues of a crop are computed once and kept only while it lives."""

from __future__ import annotations

import gc

import numpy as np

from mlmd import appearance


def _crop(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 255, (24, 30, 3), dtype=np.uint8)


def test_a_crops_look_is_computed_once_and_a_copy_gets_its_own() -> None:
    crop = _crop(1)
    first = appearance.look(crop)
    assert appearance.look(crop) is first
    other = appearance.look(crop.copy())
    assert other is not first
    assert np.array_equal(other.histogram, first.histogram) and np.array_equal(other.mean_lab, first.mean_lab)


def test_a_look_goes_with_its_crop() -> None:
    before = len(appearance._looks)
    crop = _crop(2)
    appearance.look(crop)
    assert len(appearance._looks) == before + 1
    del crop
    gc.collect()
    assert len(appearance._looks) == before
    # a new crop, which may reuse the old one's id, is looked at afresh
    again = _crop(3)
    assert np.array_equal(appearance.look(again).patch, appearance._patch(again))


def test_similarity_reads_the_kept_cues_as_it_read_the_crops() -> None:
    a, b = _crop(4), _crop(5)
    hist = float(np.minimum(appearance._histogram(a), appearance._histogram(b)).sum())
    ncc = float(np.dot(appearance._patch(a), appearance._patch(b)))
    lab = float(np.linalg.norm(appearance._mean_lab(a) - appearance._mean_lab(b)))
    wh, wp, wc = appearance.WEIGHTS
    expected = wh * hist + wp * (ncc + 1) / 2 + wc * 0.5 ** (lab / appearance.COLOUR_SCALE)
    assert abs(appearance.similarity(a, b) - expected) < 1e-5
    assert abs(appearance.similarity(a, a) - 1.0) < 1e-5
    assert appearance.similarity(a, None) == 0.0
