"""The learned detector's parts: metrics, NMS, label assignment, data, training, loading."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from mlmd_plugins.detectors.learned.data import (
    DatasetError,
    Sample,
    augment,
    load_split,
    read_labels,
    read_spec,
)
from mlmd_plugins.detectors.learned.detector import SHIPPED, LearnedDetector
from mlmd_plugins.detectors.learned.infer import nms
from mlmd_plugins.detectors.learned.loss import DetectionLoss
from mlmd_plugins.detectors.learned.model import Detector, anchor_points, count_parameters, flatten
from mlmd_plugins.detectors.learned.train import TrainConfig, save_weights
from mlmd_plugins.detectors.metrics import ImageResult, evaluate

from mlmd.components import ComponentContext
from mlmd.config import ConfigError
from mlmd.model import Category
from tests.test_detect_scenes import sim_cell

NAMES = ("a", "b")


def result(boxes, scores, classes, gt_boxes, gt_classes) -> ImageResult:
    return ImageResult(
        np.array(boxes, float).reshape(-1, 4),
        np.array(scores, float),
        np.array(classes, int),
        np.array(gt_boxes, float).reshape(-1, 4),
        np.array(gt_classes, int),
    )


def test_perfect_detections_score_map_one() -> None:
    r = result(
        [[0, 0, 10, 10], [20, 20, 40, 40]], [0.9, 0.8], [0, 1], [[0, 0, 10, 10], [20, 20, 40, 40]], [0, 1]
    )
    m = evaluate([r], NAMES)
    assert m["map50"] == pytest.approx(1.0) and m["map50_95"] == pytest.approx(1.0)


def test_a_loose_box_counts_at_iou_half_not_at_095() -> None:
    r = result([[0, 0, 10, 12]], [0.9], [0], [[0, 0, 10, 10]], [0])  # IoU 0.83
    m = evaluate([r], NAMES)
    assert m["map50"] == pytest.approx(1.0) and m["map50_95"] < 0.8


def test_a_confident_false_positive_and_a_wrong_class_lower_ap() -> None:
    fp = result([[50, 50, 60, 60], [0, 0, 10, 10]], [0.95, 0.5], [0, 0], [[0, 0, 10, 10]], [0])
    wrong = result([[0, 0, 10, 10]], [0.9], [1], [[0, 0, 10, 10]], [0])
    assert evaluate([fp], NAMES)["per_class_ap50"]["a"] == pytest.approx(0.5, abs=0.02)
    assert evaluate([wrong], NAMES)["per_class_ap50"]["a"] == 0.0


def test_nms_keeps_the_best_of_overlapping_boxes() -> None:
    boxes = torch.tensor([[0, 0, 10, 10], [1, 1, 11, 11], [30, 30, 40, 40]], dtype=torch.float32)
    keep = nms(boxes, torch.tensor([0.5, 0.9, 0.3]), 0.5)
    assert keep.tolist() == [1, 2]


def test_task_aligned_assignment_picks_cells_inside_the_box() -> None:
    model = Detector(2, width=8)
    _box_logits, cls_logits, sizes = flatten(model(torch.zeros(1, 3, 64, 64)))
    points, _strides = anchor_points(sizes)
    loss = DetectionLoss(2, model.reg_max, topk=5)
    target_scores = torch.zeros_like(cls_logits)
    target_boxes = torch.zeros(1, len(points), 4)
    fg = torch.zeros(1, len(points), dtype=torch.bool)
    decoded = torch.cat([points - 8, points + 8], -1)
    gt = torch.tensor([[0, 1, 8.0, 8.0, 40.0, 40.0]])
    loss._assign(0, gt, cls_logits[0].sigmoid(), decoded, points, target_scores, target_boxes, fg)
    chosen = points[fg[0]]
    assert 1 <= len(chosen) <= 5
    assert ((chosen > 8) & (chosen < 40)).all()
    assert target_scores[0, fg[0], 1].gt(0).all() and target_scores[0, :, 0].eq(0).all()
    assert target_scores.max() <= 1.0


def test_augmentation_moves_boxes_with_the_object() -> None:
    image = np.zeros((96, 96, 3), np.uint8)
    image[20:40, 50:70] = 255
    sample = Sample(image, np.array([[0, 50, 20, 70, 40]], np.float32), "x")
    rng = np.random.default_rng(1)
    for _ in range(10):
        view, boxes = augment(sample, rng)
        assert len(boxes) == 1
        x1, y1, x2, y2 = (round(v) for v in boxes[0, 1:])
        inside = view[y1 + 2 : y2 - 2, x1 + 2 : x2 - 2].astype(float).mean()
        outside = view.astype(float).mean()
        assert inside > 2 * outside


def test_yolo_dataset_reading_and_its_errors(tmp_path: Path) -> None:
    import cv2

    (tmp_path / "images" / "train").mkdir(parents=True)
    (tmp_path / "labels" / "train").mkdir(parents=True)
    cv2.imwrite(str(tmp_path / "images" / "train" / "one.png"), np.zeros((40, 80, 3), np.uint8))
    (tmp_path / "labels" / "train" / "one.txt").write_text("1 0.5 0.5 0.25 0.5\n")
    (tmp_path / "data.yaml").write_text(
        "path: .\ntrain: images/train\nval: images/train\nnames: {0: a, 1: b}\n"
    )
    spec = read_spec(tmp_path / "data.yaml")
    assert spec.names == ("a", "b")
    (sample,) = load_split(spec.train, spec.names, 160)
    # 80x40 letterboxed to 160: scale 2, box centred at (80, 40) of 40x40
    assert sample.boxes[0].tolist() == pytest.approx([1, 60, 20, 100, 60])
    bad = tmp_path / "bad.txt"
    bad.write_text("0 0.5 0.5 0.1 0.1\n7 0.5 0.5 0.1 0.1\n")
    with pytest.raises(DatasetError, match=r"bad\.txt:2"):
        read_labels(bad, 2)
    (tmp_path / "no.yaml").write_text("train: x\n")
    with pytest.raises(DatasetError, match="val"):
        read_spec(tmp_path / "no.yaml")


def _tiny_weights(tmp_path: Path, names: tuple[str, ...]) -> Path:
    path = tmp_path / "tiny.pt"
    save_weights(Detector(len(names), width=8), names, TrainConfig(data="-", out="-", size=160), path)
    return path


def test_weights_that_know_classes_the_cell_lacks_are_a_config_error(tmp_path: Path) -> None:
    weights = _tiny_weights(tmp_path, ("square", "gizmo"))
    detector = LearnedDetector(ComponentContext(sim_cell(), {"weights": str(weights)}, tmp_path, "learned"))
    with pytest.raises(ConfigError, match="gizmo"):
        detector.configure()
    missing = LearnedDetector(
        ComponentContext(sim_cell(), {"weights": str(tmp_path / "no.pt")}, tmp_path, "x")
    )
    with pytest.raises(ConfigError, match="weights"):
        missing.configure()


def test_boxes_without_depth_land_on_the_table_plane(tmp_path: Path) -> None:
    from tests.test_detect_scenes import Prism, draw_scene

    cell = sim_cell()
    weights = _tiny_weights(tmp_path, tuple(cell.classes))
    detector = LearnedDetector(ComponentContext(cell, {"weights": str(weights)}, tmp_path, "learned"))
    detector.configure()
    capture = draw_scene([Prism("square", 0.4, 0.0)])
    capture = dataclasses.replace(capture, depth_mm=np.zeros_like(capture.depth_mm))
    obj = detector._flat(np.array([300.0, 300.0, 340.0, 340.0]), "square", Category.DRAGGED, 0.9, capture)
    assert obj.height == pytest.approx(0.025) and obj.position[2] == pytest.approx(0.025)
    assert 0.35 < obj.position[0] < 0.45 and abs(obj.position[1]) < 0.05
    assert obj.crop.size > 0


def test_shipped_weights_match_their_manifest() -> None:
    manifest = json.loads((SHIPPED.parent / "manifest.json").read_text())["weights"]
    assert SHIPPED.name in manifest
    for name, entry in manifest.items():
        path = SHIPPED.parent / name
        assert hashlib.sha256(path.read_bytes()).hexdigest() == entry["sha256"], name
        assert path.stat().st_size == entry["bytes"] <= 20 * 1024 * 1024
        state = torch.load(path, map_location="cpu", weights_only=False)
        assert tuple(state["names"]) == tuple(sim_cell().classes)
        assert state["train"]["limit"] == entry["train_images"] and state["train"]["seed"] == entry["seed"]
        model = Detector(len(state["names"]), width=state["width"])
        assert count_parameters(model) == entry["parameters"]
        assert "mlmd train detector" in entry["command"]
        assert entry["validation"]["map50_95"] == max(
            v["map50_95"] for v in (entry["validation"], entry["validation_last"])
        )


def test_fusing_batch_norms_keeps_the_outputs() -> None:
    torch.manual_seed(0)
    model = Detector(3, width=8)
    for m in model.modules():  # batch norms with statistics of their own, not the identity
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.5, 0.5)
            m.running_var.uniform_(0.5, 2.0)
            m.weight.data.uniform_(0.5, 1.5)
    model.eval()
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        before = model(x)
        fused = model.fuse()
        after = fused(x)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fused.modules())
    for (box_a, cls_a), (box_b, cls_b) in zip(before, after, strict=True):
        assert torch.allclose(box_a, box_b, atol=1e-4) and torch.allclose(cls_a, cls_b, atol=1e-4)


def test_training_can_start_from_given_weights(tmp_path: Path) -> None:
    from mlmd_plugins.detectors.learned.train import train
    from mlmd_plugins.synthetic.dataset import write_detection

    cell = sim_cell()
    data = write_detection(tmp_path / "set", 2, seed=5, cell=cell, progress=False)
    names = tuple(cell.classes)
    start = tmp_path / "start.pt"
    model = Detector(len(names), width=8)
    for head in model.heads:  # no box scores above the evaluation's threshold: a quick evaluation
        torch.nn.init.constant_(head.cls[-1].bias, -12.0)
    save_weights(model, names, TrainConfig(data="-", out="-", size=96), start)
    cfg = TrainConfig(data=str(data), out=str(tmp_path / "run"), epochs=1, batch=2, size=96, width=8)
    # lr 0: the run's weights are the ones it started from
    train(dataclasses.replace(cfg, lr=0.0, init=str(start)), progress=False)
    got = torch.load(tmp_path / "run" / "best.pt", weights_only=False)["model"]
    want = torch.load(start, weights_only=False)["model"]
    convs = [k for k in want if k.endswith("conv.weight")]
    assert convs and all(torch.equal(got[k], want[k]) for k in convs)
    with pytest.raises(DatasetError, match="width"):
        train(dataclasses.replace(cfg, out=str(tmp_path / "r2"), width=16, init=str(start)), progress=False)
