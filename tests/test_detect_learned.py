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
    letterbox,
    load_split,
    read_labels,
    read_spec,
)
from mlmd_plugins.detectors.learned.detector import SHIPPED, LearnedDetector
from mlmd_plugins.detectors.learned.infer import nms, postprocess
from mlmd_plugins.detectors.learned.loss import DetectionLoss
from mlmd_plugins.detectors.learned.model import (
    Detector,
    anchor_points,
    count_parameters,
    decode_distances,
    distances_to_boxes,
    flatten,
    network_of,
)
from mlmd_plugins.detectors.learned.paste import _turn, object_mask, paste, pieces_of
from mlmd_plugins.detectors.learned.train import EMA, TrainConfig, save_weights
from mlmd_plugins.detectors.metrics import ImageResult, evaluate

from mlmd.components import ComponentContext, StageError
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


def _table_with(discs, size=200, table=(40, 90, 40)) -> tuple[np.ndarray, np.ndarray]:
    """A uniform table with filled discs (class, cx, cy, r, colour); image and boxes."""
    import cv2

    image = np.full((size, size, 3), table, np.uint8)
    boxes = []
    for cls, cx, cy, r, colour in discs:
        cv2.circle(image, (cx, cy), r, colour, -1)
        boxes.append([cls, cx - r, cy - r, cx + r + 1, cy + r + 1])
    return image, np.array(boxes, np.float32).reshape(-1, 5)


def test_an_objects_mask_is_what_differs_from_the_table_around_it() -> None:
    image, _ = _table_with([(0, 50, 50, 12, (200, 60, 60))])
    image[50, 50] = (40, 90, 40)  # a hole (like depth's or a letter's) is filled
    mask, table = object_mask(image, (30, 30, 71, 71))
    assert table.tolist() == [40, 90, 40]
    assert abs(int(mask.sum()) - np.pi * 12**2) < 0.1 * np.pi * 12**2
    assert mask[50, 50] == 1 and mask[:30].sum() == 0 and mask[:, 71:].sum() == 0


def test_an_object_lying_in_a_container_is_one_piece_with_it() -> None:
    import cv2

    image, _ = _table_with([(0, 150, 50, 10, (200, 200, 60))])
    cv2.rectangle(image, (20, 100), (90, 170), (230, 230, 230), -1)  # a container
    cv2.circle(image, (55, 135), 10, (200, 60, 60), -1)  # lying in it
    boxes = np.array(
        [[0, 140, 40, 161, 61], [8, 20, 100, 91, 171], [0, 45, 125, 66, 146], [1, 0, 0, 12, 12]], np.float32
    )
    pieces = pieces_of(image, boxes)
    # the object at the image's corner is cut by its edge and left out
    assert sorted(len(p.boxes) for p in pieces) == [1, 2]
    group = next(p for p in pieces if len(p.boxes) == 2)
    single = next(p for p in pieces if len(p.boxes) == 1)
    assert not group.rotatable and single.rotatable
    assert sorted(group.boxes[:, 0].tolist()) == [0, 8]


def test_a_turned_round_object_keeps_a_tight_box() -> None:
    image, boxes = _table_with([(3, 100, 100, 15, (220, 120, 30))])
    (piece,) = pieces_of(image, boxes)
    rng = np.random.default_rng(0)
    for _ in range(10):
        patch, mask, local = _turn(piece, rng)
        w, h = local[0, 3] - local[0, 1], local[0, 4] - local[0, 2]
        # a disc's box is the same at any angle (up to the 0.9-1.1 rescale); turned
        # corners of the label box would be up to 41 % wider
        assert 0.85 * 31 <= w <= 1.15 * 31 and abs(w - h) <= 2
        ys, xs = np.nonzero(mask > 0.5)
        assert abs((xs.min() + xs.max()) / 2 - (local[0, 1] + local[0, 3]) / 2) <= 1.5
        assert patch[int(ys.mean()), int(xs.mean())].tolist() != [40, 90, 40]


def test_pasted_pieces_land_on_free_table_with_their_boxes() -> None:
    source, boxes = _table_with([(2, 40, 40, 12, (200, 60, 200)), (5, 100, 100, 14, (240, 240, 60))])
    bank = pieces_of(source, boxes)
    # a darker table: pasted objects are dimmed with it
    target, obstacles = _table_with([(1, 100, 100, 30, (30, 30, 200))], size=224, table=(20, 45, 20))
    rng = np.random.default_rng(3)
    out, pasted = paste(target, obstacles, bank, rng, count=4)
    assert 1 <= len(pasted) <= 4 and set(pasted[:, 0].tolist()) <= {2.0, 5.0}
    for _cls, x1, y1, x2, y2 in pasted:
        assert 0 <= x1 < x2 <= 224 and 0 <= y1 < y2 <= 224
        # no overlap with the object already there
        o = obstacles[0, 1:]
        assert min(x2, o[2]) <= max(x1, o[0]) or min(y2, o[3]) <= max(y1, o[1])
        cx, cy = int((x1 + x2) / 2), int((y1 + y2) / 2)
        assert out[cy, cx].tolist() != [20, 45, 20]
        assert out[cy, cx].max() < 200  # dimmed to the darker table (a hue turn keeps value)
    assert np.array_equal(out[100, 100], target[100, 100])


def test_augmentation_with_a_bank_adds_objects_inside_the_window() -> None:
    source, boxes = _table_with([(4, 60, 60, 12, (200, 60, 200))], size=160)
    bank = pieces_of(source, boxes)
    sample = Sample(*_table_with([(1, 40, 40, 10, (220, 220, 40))], size=160), "x")
    rng = np.random.default_rng(0)
    counts = []
    for _ in range(20):
        view, got = augment(sample, rng, crop=128, bank=bank, paste=3)
        assert view.shape == (128, 128, 3)
        assert ((got[:, 1:] >= 0) & (got[:, 1:] <= 128)).all()
        counts.append(int((got[:, 0] == 4).sum()))
    assert max(counts) >= 2 and 0 in counts  # some views keep only their own objects
    # without a bank the views are those of before (same random draws)
    a = augment(sample, np.random.default_rng(5), crop=128)
    b = augment(sample, np.random.default_rng(5), crop=128, bank=bank, paste=0)
    assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_weight_averaging_follows_the_model_and_its_batch_norm_statistics() -> None:
    torch.manual_seed(0)
    model = Detector(2, width=8)
    ema = EMA(model, decay=0.9, ramp=1e-6)  # no ramp: decay 0.9 from the first step
    before = {k: v.clone() for k, v in ema.model.state_dict().items()}
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    model.stem[0].bn.running_mean.fill_(2.0)
    ema.update(model)
    after = ema.model.state_dict()
    w = "stem.0.conv.weight"
    assert torch.allclose(after[w], before[w] + 0.1, atol=1e-5)
    assert torch.allclose(after["stem.0.bn.running_mean"], torch.full((4,), 0.2), atol=1e-6)
    assert not any(p.requires_grad for p in ema.model.parameters())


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
        assert count_parameters(network_of(state)) == entry["parameters"]
        assert "mlmd train detector" in entry["command"]
        if state.get("refiner"):  # the refiner's own training, recorded beside the detector's
            assert "mlmd train refiner" in entry["command"]
            assert entry["refiner"]["train"] == state["refiner"]["train"]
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
    with pytest.raises(DatasetError, match="heads 16"):
        train(
            dataclasses.replace(cfg, out=str(tmp_path / "r3"), head_width=16, init=str(start)), progress=False
        )


def test_the_head_width_is_kept_in_the_weights_file_and_old_files_load(tmp_path: Path) -> None:
    names = ("a", "b", "c")
    narrow = Detector(len(names), width=8, head_width=12)
    assert narrow.heads[0].cls[0].conv.out_channels == 12
    assert count_parameters(narrow) < count_parameters(Detector(len(names), width=8))
    save_weights(narrow, names, TrainConfig(data="-", out="-", size=96), tmp_path / "n.pt")
    state = torch.load(tmp_path / "n.pt", weights_only=False)
    loaded = network_of(state)
    assert loaded.head_width == 12
    assert all(
        torch.equal(v.half().float(), loaded.state_dict()[k].float()) for k, v in narrow.state_dict().items()
    )
    del state["head_width"]  # a file written before the setting: the old default heads
    state["model"] = Detector(len(names), width=8).state_dict()
    assert network_of(state).head_width == 64


def test_postprocess_decodes_only_the_cells_above_the_threshold_with_the_same_boxes() -> None:
    torch.manual_seed(3)
    model = Detector(3, width=8)
    for head in model.heads:  # a spread of scores around the threshold
        torch.nn.init.normal_(head.cls[-1].bias, -1.0, 1.5)
    model.eval()
    with torch.no_grad():
        outputs = model(torch.rand(2, 3, 96, 128))
    got = postprocess(outputs, model.reg_max, conf=0.3, iou=0.5)
    # every cell decoded, then the threshold and the same class-wise NMS
    box_logits, cls_logits, sizes = flatten(outputs)
    points, strides = anchor_points(sizes)
    every = distances_to_boxes(points, decode_distances(box_logits, model.reg_max) * strides[:, None])
    for b, (boxes, scores, classes) in enumerate(got):
        best, cls = cls_logits[b].sigmoid().max(-1)
        sel = best > 0.3
        assert 0 < len(boxes) <= int(sel.sum())
        bx, sc, cl = every[b][sel], best[sel], cls[sel]
        keep = nms(bx + cl[:, None].float() * 10000.0, sc, 0.5)
        np.testing.assert_allclose(boxes, bx[keep].numpy(), atol=1e-4)
        np.testing.assert_allclose(scores, sc[keep].numpy(), atol=1e-6)
        np.testing.assert_array_equal(classes, cl[keep].numpy())


def test_train_detector_flags_reach_the_training_config(tmp_path, monkeypatch) -> None:
    import argparse

    from mlmd_plugins.detectors import commands
    from mlmd_plugins.detectors.learned import train as train_module

    seen = {}

    def fake_train(cfg, progress, resume):
        seen["cfg"] = cfg
        return {}

    monkeypatch.setattr(train_module, "train", fake_train)
    parser = argparse.ArgumentParser()
    commands.setup_train(parser)
    data = str(tmp_path / "data.yaml")
    args = parser.parse_args([data, "--out", str(tmp_path), "--paste", "0", "--ema", "0"])
    commands.run_train(args)
    assert (seen["cfg"].paste, seen["cfg"].ema) == (0, 0.0)
    defaults = parser.parse_args([str(tmp_path / "data.yaml"), "--out", str(tmp_path)])
    assert (defaults.paste, defaults.ema) == (train_module.TrainConfig.paste, train_module.TrainConfig.ema)


def test_a_non_square_camera_image_is_padded_only_to_the_coarsest_stride(tmp_path: Path) -> None:
    image = np.zeros((360, 640, 3), np.uint8)
    padded, scale = letterbox(image, 640, 16)
    assert padded.shape == (368, 640, 3) and scale == 1.0  # not 640x640
    assert letterbox(image, 640)[0].shape == (640, 640, 3)  # training's square input
    detector = LearnedDetector(
        ComponentContext(
            sim_cell(), {"weights": str(_tiny_weights(tmp_path, tuple(sim_cell().classes)))}, tmp_path, "x"
        )
    )
    boxes, scores, classes = detector.boxes(image)  # the pyramid's levels line up
    assert boxes.shape[1:] == (4,) and len(scores) == len(classes) == len(boxes)


def test_detect_measures_the_boxes_with_depth_read_beside_the_network(tmp_path: Path) -> None:
    from mlmd_plugins.detectors import geometry

    from tests.test_detect_scenes import Prism, draw_scene

    cell = sim_cell()
    weights = _tiny_weights(tmp_path, tuple(cell.classes))
    detector = LearnedDetector(
        ComponentContext(cell, {"weights": str(weights), "conf": 0.0}, tmp_path, "learned")
    )
    capture = draw_scene([Prism("square", 0.4, 0.0), Prism("hexagon", 0.45, 0.1)])
    scene = detector.detect(capture)
    assert scene.objects  # conf 0: the untrained network's boxes all stand
    heights = geometry.height_map(capture, cell.table.height, cell.camera.depth_unit_m)
    boxes, _, _ = detector.boxes(capture.rgb, heights)  # the serial path: the same boxes
    assert sorted(o.box for o in scene.objects) == sorted(tuple(float(v) for v in b) for b in boxes)
    # the depth's errors still reach the caller from the other thread
    bad = dataclasses.replace(capture, depth_mm=capture.depth_mm[:-8])
    with pytest.raises(StageError, match="depth image"):
        detector.detect(bad)
