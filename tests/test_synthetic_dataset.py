"""`mlmd synth` datasets: YOLO detection sets, video sets with manifest, seeds (issue 3)."""

from __future__ import annotations

import argparse
import csv
import io
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from mlmd_plugins import synthetic
from mlmd_plugins.synthetic.dataset import Progress, split_seeds, write_videos

from mlmd.config import load_cell_config

CELL_PATH = Path(__file__).resolve().parent.parent / "cell_configs" / "sim_cell.yaml"


@pytest.fixture(scope="module")
def cell():
    return load_cell_config(CELL_PATH)


def test_split_is_nine_to_one_with_disjoint_seeds():
    train, test = split_seeds(3, 100)
    assert len(train) == 90 and len(test) == 10
    assert not set(train) & set(test) and len(set(train)) == 90
    assert split_seeds(3, 100) == (train, test)
    assert split_seeds(4, 100) != (train, test)


def _synth(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    synthetic.setup_synth(parser)
    return synthetic.run_synth(parser.parse_args(argv))


def test_detection_set_labels_match_rendered_objects(tmp_path, cell):
    assert _synth(["--seed", "2", "--quiet", "detection", str(tmp_path), "--images", "10"]) == 0
    root = tmp_path / "detection"
    data = yaml.safe_load((root / "data.yaml").read_text())
    names = [data["names"][i] for i in range(len(data["names"]))]
    assert names == list(cell.class_names())
    train = sorted((root / "images" / "train").glob("*.png"))
    test = sorted((root / "images" / "test").glob("*.png"))
    assert len(train) == 9 and len(test) == 1
    seen = set()
    for image in train + test:
        split = image.parent.name
        depth = cv2.imread(str(root / "depth" / split / image.name), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16 and depth.shape == (640, 640)
        truth = json.loads((root / "truth" / split / f"{image.stem}.json").read_text())
        labels = (root / "labels" / split / f"{image.stem}.txt").read_text().split("\n")
        rows = [list(map(float, line.split())) for line in labels if line]
        assert len(rows) == len(truth["objects"])
        for row, obj in zip(rows, truth["objects"], strict=True):
            cls, xc, yc, w, h = row
            assert names[int(cls)] == obj["class_name"]
            seen.add(obj["class_name"])
            u, v = obj["pixel_centre"]
            assert abs(xc * 640 - u) <= w * 640 / 2 and abs(yc * 640 - v) <= h * 640 / 2
            # the object's top is at its height in the depth image at its centre (eq. 2)
            d = depth[round(v), round(u)]
            if d and obj["category"] == "dragged":
                assert d == pytest.approx(450 - obj["position"][2] * 1000, abs=3)
    assert len(seen) >= 6


def test_video_set_one_folder_per_class_with_manifest(tmp_path, cell):
    rows = write_videos(tmp_path, 2, 1, cell, progress=False, types=("follow_motion",))
    manifest = list(csv.DictReader((tmp_path / "videos" / "manifest.csv").open()))
    assert len(manifest) == len(rows) == 2
    assert {r["split"] for r in manifest} == {"train", "test"}
    assert {r["lighting"] for r in manifest} == {"bright"}  # the first of each split is bright
    for r in manifest:
        path = tmp_path / "videos" / r["path"]
        assert path.parent.name == "follow_motion" and path.is_file()
        cap = cv2.VideoCapture(str(path))
        assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == int(r["frames"])
        cap.release()
        truth = json.loads(path.with_suffix(".json").read_text())
        assert truth["task"] == 4 and truth["seed"] == int(r["seed"])
        assert int(r["label"]) == 2


def test_progress_bar_writes_to_its_stream():
    out = io.StringIO()
    bar = Progress(4, "videos", stream=out)
    for _ in range(4):
        bar.step()
    assert "4/4" in out.getvalue() and out.getvalue().endswith("\n")


def test_synth_command_is_registered_and_bad_cell_is_reported(tmp_path, capsys):
    found = []
    synthetic.register_commands(lambda path, help, setup, run: found.append(path))
    assert found == [("synth",)]
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\n")
    assert _synth(["--cell", str(bad), "detection", str(tmp_path), "--images", "1"]) == 2
    assert "camera" in capsys.readouterr().err


def test_sources_are_registered():
    names = {}
    synthetic.register_scene_sources(lambda n, f: names.setdefault("scene", n))
    synthetic.register_demo_sources(lambda n, f: names.setdefault("demo", n))
    assert names == {"scene": "synthetic", "demo": "synthetic"}
