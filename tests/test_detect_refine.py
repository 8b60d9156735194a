"""The learned detector's refiner: windows, rescoring, training and loading."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from mlmd_plugins.detectors.learned.detector import LearnedDetector
from mlmd_plugins.detectors.learned.model import Detector
from mlmd_plugins.detectors.learned.refine import (
    CROP,
    HEIGHT_UNIT_M,
    RefineConfig,
    Refiner,
    channels,
    load_refiner,
    refine,
    size_features,
    train_refiner,
    window,
    windows_of,
)
from mlmd_plugins.detectors.learned.train import TrainConfig, save_weights

from mlmd.components import ComponentContext
from tests.test_detect_scenes import sim_cell


def test_a_window_is_centred_on_its_box_and_turns_about_it() -> None:
    image = np.zeros((100, 120, 3), np.uint8)
    image[40:50, 70:80] = 255  # a 10 px square centred at (75, 45)
    out = window(image, (75.0, 45.0), 20.0)
    # 20 px of image on CROP px: the square fills the middle half
    middle = out[CROP // 4 + 2 : 3 * CROP // 4 - 2, CROP // 4 + 2 : 3 * CROP // 4 - 2]
    assert middle.min() > 200 and out[:4].max() < 30 and out[:, -4:].max() < 30
    turned = window(image, (75.0, 45.0), 20.0, 45.0)
    # a square turned by 45 degrees: its corners reach the middle of the window's sides
    assert turned[CROP // 2, CROP // 2 - CROP // 3].max() > 100 and turned[CROP // 4, CROP // 4].max() < 60


def test_size_features_do_not_change_with_a_quarter_turn() -> None:
    boxes = np.array([[10.0, 10.0, 50.0, 30.0], [10.0, 10.0, 30.0, 50.0], [0.0, 0.0, 64.0, 64.0]])
    f = size_features(boxes)
    assert f[0] == pytest.approx(f[1])
    assert f[2, 0] == pytest.approx(np.log(2.0)) and f[2, 1] == pytest.approx(0.0)


def test_heights_become_a_channel_and_missing_depth_is_zero() -> None:
    rgb = np.full((40, 40, 3), 255, np.uint8)
    heights = np.full((40, 40), 0.025, np.float32)
    heights[:9] = np.nan  # a hole along the top of the window (it starts at row 7)
    heights[20, 20] = np.nan  # and one in its middle
    (got,) = windows_of(rgb, heights, np.array([[10.0, 10.0, 30.0, 30.0]]))
    assert got.shape == (CROP, CROP, 4) and got[..., :3].min() == pytest.approx(1.0)
    assert not np.isnan(got).any() and got[0, CROP // 2, 3] == 0.0
    # a one-pixel hole only dents the interpolated window where it was
    assert np.isclose(got[..., 3], 0.025 / HEIGHT_UNIT_M).mean() > 0.8
    assert channels(rgb, None, (20.0, 20.0), 40.0)[..., 3].max() == 0.0


def _refiner_that_says(cls: int, num_classes: int) -> Refiner:
    """A refiner whose answer is ``cls`` (with probability about 0.9) whatever it sees."""
    refiner = Refiner(num_classes, width=4)
    last = refiner.head[-1]
    torch.nn.init.zeros_(last.weight)
    with torch.no_grad():
        last.bias.fill_(0.0)
        last.bias[cls] = float(np.log(0.9 * num_classes / 0.1))
    return refiner.eval()


def test_the_refiners_class_replaces_the_detectors_and_duplicates_merge() -> None:
    rgb = np.zeros((100, 100, 3), np.uint8)
    # the detector put a hexagon and a pentagon box on one object, and one box elsewhere
    boxes = np.array([[10, 10, 30, 30], [11, 10, 31, 30], [60, 60, 80, 80]], np.float32)
    scores = np.array([0.6, 0.5, 0.8], np.float32)
    got_boxes, got_scores, got_classes = refine(_refiner_that_says(2, 4), rgb, None, boxes, scores, 0.25, 0.6)
    assert got_classes.tolist() == [2, 2]
    p = torch.softmax(_refiner_that_says(2, 4).head[-1].bias, 0)[2].item()
    assert got_scores.tolist() == pytest.approx([np.sqrt(0.8 * p), np.sqrt(0.6 * p)], rel=1e-4)
    assert got_boxes[1].tolist() == [10, 10, 30, 30]  # the better of the two duplicates
    # a refiner that sees only table: the scores fall below the threshold
    background = _refiner_that_says(4, 4)
    assert len(refine(background, rgb, None, boxes, scores, 0.25, 0.6)[0]) == 0
    none = refine(background, rgb, None, np.zeros((0, 4), np.float32), np.zeros(0, np.float32), 0.25, 0.6)
    assert [len(a) for a in none] == [0, 0, 0]


def test_a_trained_refiner_rides_in_the_detectors_weights_file(tmp_path, monkeypatch) -> None:
    from mlmd_plugins.detectors.learned import refine as refine_module
    from mlmd_plugins.synthetic.dataset import write_detection

    cell = sim_cell()
    data = write_detection(tmp_path / "set", 2, seed=5, cell=cell, progress=False)
    names = tuple(cell.classes)
    det = tmp_path / "det.pt"
    save_weights(Detector(len(names), width=8), names, TrainConfig(data="-", out="-", size=160), det)
    cfg = RefineConfig(
        data=str(data),
        detector=str(det),
        out=str(tmp_path / "run"),
        cell=str(cell.source),
        epochs=3,
        width=4,
        batch=16,
        threads=1,
    )
    accuracy = refine_module._accuracy

    def detector_retrained_meanwhile(*args):  # the detector's run writes a newer best.pt
        save_weights(Detector(len(names), width=8), names, TrainConfig(data="-", out="-", size=96), det)
        return accuracy(*args)

    monkeypatch.setattr(refine_module, "_accuracy", detector_retrained_meanwhile)
    train_refiner(cfg, progress=False)
    lines = (tmp_path / "run" / "refiner_metrics.jsonl").read_text().splitlines()
    losses = [json.loads(line)["loss"] for line in lines]
    assert len(losses) == 3 and losses[-1] < losses[0]
    state = torch.load(tmp_path / "run" / "best.pt", weights_only=False)
    assert state["names"] == list(names) and state["refiner"]["width"] == 4
    assert state["size"] == 96  # the detector's file as it was when the refiner was saved
    assert load_refiner(state["refiner"], len(names)) is not None and load_refiner(None, 3) is None
    detector = LearnedDetector(
        ComponentContext(cell, {"weights": str(tmp_path / "run" / "best.pt")}, tmp_path, "learned")
    )
    detector.configure()
    assert detector.refiner is not None
