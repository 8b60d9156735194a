"""The demo's objects (``plugins/vcm/objects.py``): the features of START and END as
detected, the head on them, the classifier reading them, and real renders read."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from mlmd_plugins.synthetic.dataset import write_videos
from mlmd_plugins.vcm import training_items
from mlmd_plugins.vcm.classifier import VcmClassifier
from mlmd_plugins.vcm.model import VcmConfig
from mlmd_plugins.vcm.objects import (
    MATCH_M,
    OBJECT_FEATURES,
    ObjectReader,
    fit_objects_head,
    object_features,
)
from mlmd_plugins.vcm.train import TrainSettings, train

from mlmd.config import ConfigError, load_cell_config
from mlmd.model import Category, Demo, DetectedObject, KeyFrame, KeyFrameKind, ObservedDemo

RENDER_CELL = Path(__file__).resolve().parent.parent / "plugins" / "vcm" / "weights" / "render_cell_320.yaml"
SHIPPED = RENDER_CELL.parent / "vcm.pt"
NAMES = (
    "containers",
    "end_containers",
    "start_table",
    "start_in",
    "end_table",
    "end_in",
    "moved",
    "arrived",
    "arrived_in",
    "arrived_table",
    "stayed",
    "arrived_classes",
)


def _obj(name: str, xy: tuple[float, float], box: tuple[float, float, float, float]) -> DetectedObject:
    category = Category.BASE if name.endswith("container") else Category.DRAGGED
    centre = ((box[0] + box[2]) / 2, (box[1] + box[3]) / 2)
    crop = np.zeros((2, 2, 3), np.uint8)
    return DetectedObject(
        name, category, 0.9, box, centre, (xy[0], xy[1], 0.02), 0.02, (0.03, 0.03), 0.0, crop
    )


def _counts(features: np.ndarray) -> dict[str, int]:
    assert features.shape == (OBJECT_FEATURES,) and features.dtype == np.float32
    return {name: round(3 * float(v)) for name, v in zip(NAMES, features[:-1], strict=True)}


CONTAINER = _obj("white_container", (0.45, 0.05), (100, 100, 160, 160))


def test_a_part_put_into_a_container_is_moved_and_arrived_in_it_and_the_other_stayed():
    start = [
        CONTAINER,
        _obj("square", (0.30, -0.1), (40, 40, 60, 60)),
        _obj("round", (0.55, 0.2), (200, 200, 220, 220)),
    ]
    # the container hidden at END by the part on its rim: START's containers say where "in" is
    end = [
        _obj("square", (0.46, 0.06), (125, 125, 140, 140)),
        _obj("round", (0.55, 0.2), (200, 200, 220, 220)),
    ]
    counts = _counts(object_features(start, end))
    assert counts == {
        "containers": 1,
        "end_containers": 0,
        "start_table": 2,
        "start_in": 0,
        "end_table": 1,
        "end_in": 1,
        "moved": 1,
        "arrived": 1,
        "arrived_in": 1,
        "arrived_table": 0,
        "stayed": 1,
        "arrived_classes": 1,
    }
    assert object_features(start, end)[-1] == 0.0  # not every object moved


def test_a_part_nudged_less_than_the_match_distance_stayed_and_a_rearrangement_moves_all():
    a, b = _obj("flower", (0.30, 0.0), (40, 40, 60, 60)), _obj("hexagon", (0.50, 0.1), (200, 40, 220, 60))
    nudged = _obj("flower", (0.30 + 0.6 * MATCH_M, 0.0), (41, 40, 61, 60))
    counts = _counts(object_features([a, b], [nudged, b]))
    assert counts["moved"] == counts["arrived"] == 0 and counts["stayed"] == 2
    swapped = [
        _obj("flower", (0.50, 0.1), (200, 40, 220, 60)),
        _obj("hexagon", (0.30, 0.0), (40, 40, 60, 60)),
    ]
    # each went where the other was: by place alone nothing moved, and that is what is read
    assert _counts(object_features([a, b], swapped))["moved"] == 0
    far = [
        _obj("flower", (0.40, -0.2), (100, 250, 120, 270)),
        _obj("hexagon", (0.35, 0.2), (250, 100, 270, 120)),
    ]
    features = object_features([a, b], far)
    counts = _counts(features)
    assert (
        counts["moved"] == counts["arrived"] == counts["arrived_table"] == 2
        and counts["arrived_classes"] == 2
    )
    assert features[-1] == 1.0


def _separable(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    labels = np.arange(n) % 5
    features = rng.normal(0, 0.05, (n, OBJECT_FEATURES)).astype(np.float32)
    features[np.arange(n), labels] += 1.0  # each class raises its own count
    return features, labels


def test_the_objects_head_learns_counts_that_separate_the_types_and_checks_its_input():
    rng = np.random.default_rng(0)
    x, y = _separable(rng, 60)
    head = fit_objects_head(x, y, 5, seed=0, label_smoothing=0.1, members=3)
    assert head.members == 3
    test_x, test_y = _separable(rng, 40)
    with torch.inference_mode():
        predicted = head(torch.from_numpy(test_x)).argmax(1).numpy()
    assert (predicted == test_y).mean() == 1.0
    with pytest.raises(ValueError, match=f"expected \\(N, {OBJECT_FEATURES}\\)"):
        fit_objects_head(x[:, :5], y, 5, seed=0, label_smoothing=0.1, members=1)


@pytest.fixture(scope="module")
def with_objects(tmp_path_factory, toy) -> tuple[Path, Path]:
    """A tiny toy classifier with a changes head, and a copy with an objects head beside it
    (fitted on made-up counts: the classifier's plumbing is under test, not its accuracy)."""
    tr, val = training_items(toy, None, 0.25, 0)
    out = tmp_path_factory.mktemp("run")
    tiny = VcmConfig(frames=4, image_size=32, dim=48, depth=2, heads=2)
    train(tr, val, TrainSettings(model=tiny, epochs=1), out, progress=False, log=lambda s: None)
    x, y = _separable(np.random.default_rng(1), 50)
    head = fit_objects_head(x, y, 5, seed=0, label_smoothing=0.1, members=2)
    data = torch.load(out / "vcm.pt", weights_only=True)
    data["objects"] = {
        "state_dict": head.state_dict(),
        "features": OBJECT_FEATURES,
        "members": 2,
        "pool_weights": [0.5, 1.5],
    }
    torch.save(data, out / "objects.pt")
    return out / "vcm.pt", out / "objects.pt"


def _observed(video: Path, start: list[DetectedObject], end: list[DetectedObject]) -> ObservedDemo:
    demo = Demo(video, 10.0, 20, 48, 48)
    frames = (
        KeyFrame(0, 0.0, KeyFrameKind.START, None, tuple(start)),
        KeyFrame(19, 1.9, KeyFrameKind.END, None, tuple(end)),
    )
    return ObservedDemo(demo, frames)


def test_the_classifier_reads_the_demos_objects_when_its_weights_have_the_head(with_objects, toy):
    # read always (1): the toy network's certainty is not under test
    plain, objects = (
        VcmClassifier({"weights": str(p), "threads": 1, "read_objects_below": 1}) for p in with_objects
    )
    assert not plain.reads_demo_objects and objects.reads_demo_objects
    video = next(toy.rglob("*.mp4"))
    start = [CONTAINER, _obj("square", (0.30, -0.1), (40, 40, 60, 60))]
    end = [CONTAINER, _obj("square", (0.46, 0.06), (125, 125, 140, 140))]
    seen = _observed(video, start, end)
    without = objects.probabilities(video)
    # none detected (the early detection failed): the output without them, with its own pool
    assert objects.probabilities(video, observed=lambda: None) == without
    assert plain.probabilities(video) == without  # the same network and changes head
    read = objects.probabilities(video, observed=lambda: seen)
    assert read != without and abs(sum(read.values()) - 1.0) < 1e-6
    # weights without the head never call for them
    assert plain.probabilities(video, observed=lambda: pytest.fail("not to be read")) == without


def test_an_objects_head_reading_other_features_is_refused_with_the_way_to_refit_it(with_objects, tmp_path):
    data = torch.load(with_objects[1], weights_only=True)
    data["objects"]["features"] = OBJECT_FEATURES - 1
    torch.save(data, tmp_path / "old.pt")
    with pytest.raises(ConfigError, match=r"objects head reads 12 numbers.*--cell") as err:
        VcmClassifier({"weights": str(tmp_path / "old.pt")}).configure()
    assert "old.pt" in str(err.value)


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> Path:
    """A rearrangement and a follow motion rendered as the shipped weights' data is."""
    out = tmp_path_factory.mktemp("rendered")
    write_videos(
        out, 1, 5, load_cell_config(RENDER_CELL), progress=False, types=("rearrange", "follow_motion")
    )
    return out / "videos"


def test_rendered_demos_read_as_their_objects_moved(rendered):
    # real renders of the shipped weights' data, read by the cell's own detector as a job reads them
    with ObjectReader(RENDER_CELL) as reader:
        rearranged = reader.read_all(sorted((rendered / "rearrange").glob("*.mp4")))
        followed = reader.read_all(sorted((rendered / "follow_motion").glob("*.mp4")))
    assert len(rearranged) == len(followed) == 1
    for features in rearranged:
        counts = _counts(features)
        assert counts["containers"] == 0 and counts["moved"] >= 2 and features[-1] == 1.0
    for features in followed:
        counts = _counts(features)
        assert counts["containers"] == 0 and counts["moved"] == 1 and counts["stayed"] == 1


def test_training_with_a_cell_fits_an_objects_head_and_the_file_reads_it(toy, tmp_path):
    # the toy videos are 48 px: a cell whose camera is that size reads them (it finds little
    # in them; the training's plumbing is under test here, the counts above)
    text = RENDER_CELL.read_text()
    old = "intrinsics: {width: 320, height: 320, fx: 233.0, fy: 233.0, cx: 160.0, cy: 160.0}"
    assert old in text
    cell = tmp_path / "cell48.yaml"
    cell.write_text(
        text.replace(old, "intrinsics: {width: 48, height: 48, fx: 35.0, fy: 35.0, cx: 24.0, cy: 24.0}")
    )
    tr, val = training_items(toy, None, 0.25, 0)
    tiny = VcmConfig(frames=4, image_size=32, dim=48, depth=2, heads=2)
    settings = TrainSettings(model=tiny, epochs=1, objects_cell=str(cell), head_members=2)
    metrics = train(tr, val, settings, tmp_path / "run", progress=False, log=lambda s: None)
    assert metrics["objects_head"]["cell"] == str(cell) and metrics["objects_head"]["members"] == 2
    assert metrics["validation_without_objects"]["videos"] == metrics["validation"]["videos"] == len(val)
    classifier = VcmClassifier({"weights": str(tmp_path / "run" / "vcm.pt"), "threads": 1})
    assert classifier.reads_demo_objects
    assert classifier.loaded.objects.members == 2


def test_the_objects_are_waited_for_only_where_the_others_leave_the_classifier_unsure(with_objects, toy):
    video = next(toy.rglob("*.mp4"))
    asked = []

    def observed():
        asked.append(1)
        return _observed(video, [CONTAINER], [CONTAINER])

    sure = VcmClassifier({"weights": str(with_objects[1]), "threads": 1, "read_objects_below": 0.2})
    # five video types: the top one always has at least 0.2, so the objects are never needed
    assert sure.probabilities(video, observed=observed) == sure.probabilities(video)
    assert asked == []
    always = VcmClassifier({"weights": str(with_objects[1]), "threads": 1})  # the default: always
    assert always.read_objects_below == 1.0
    always.probabilities(video, observed=observed)
    assert asked == [1]
    for bad in (0, 1.5, "0.9", True):
        with pytest.raises(ConfigError, match="read_objects_below"):
            VcmClassifier({"weights": str(with_objects[1]), "read_objects_below": bad})


def test_a_training_run_with_a_cell_whose_camera_did_not_record_the_demos_is_refused_first(
    toy, tmp_path, capsys
):
    import argparse

    from mlmd_plugins.vcm import run_train, setup_train

    parser = argparse.ArgumentParser()
    setup_train(parser)
    # the toy videos are 48 px, the render cell's camera 320 px: nothing is trained
    args = parser.parse_args(
        [str(toy), "--out", str(tmp_path / "run"), "--cell", str(RENDER_CELL), "--quiet"]
    )
    assert run_train(args) == 2
    said = capsys.readouterr().err
    assert "48x48" in said and "320x320" in said and "--cell" in said
    assert not (tmp_path / "run" / "last.pt").exists()


def test_the_bench_reads_the_test_demos_objects_as_a_job_and_times_the_wait(rendered):
    from mlmd_plugins.vcm.bench import evaluate, latency
    from mlmd_plugins.vcm.dataset import scan

    items = scan(rendered)
    classifier = VcmClassifier({"weights": str(SHIPPED), "threads": 1})
    with ObjectReader(RENDER_CELL) as reader:
        read = evaluate(classifier, items, progress=False, reader=reader)
        timed = latency(classifier, items[0].path, runs=2, reader=reader)
    without = evaluate(classifier, items, progress=False)
    assert read["videos"] == without["videos"] == 2
    assert read["objects_read_share"] == 1.0 and without["objects_read_share"] is None
    assert read["accuracy"] == 1.0  # the shipped file, a rearrangement and a follow motion
    assert timed["runs"] == 2 and timed["objects_waited_for"] is True
    # the wait is in each run: begun inside it, the detection ends before it does
    assert 0 < timed["objects_median_ms"] <= timed["median_ms"]


def test_read_always_means_always_even_where_the_others_round_to_certainty(with_objects, toy, monkeypatch):
    video = next(toy.rglob("*.mp4"))
    classifier = VcmClassifier({"weights": str(with_objects[1]), "threads": 1})
    real = classifier._fused

    def certain_without_objects(p, changes, objects=None):
        if objects is not None:
            return real(p, changes, objects)
        return {name: float(name == "rearrange") for name in real(p, changes)}

    monkeypatch.setattr(classifier, "_fused", certain_without_objects)
    asked = []
    classifier.probabilities(
        video, observed=lambda: asked.append(1) or _observed(video, [CONTAINER], [CONTAINER])
    )
    assert asked == [1]
