"""``mlmd bench detect`` end to end on a few rendered images, and its target checks."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest
from mlmd_plugins.detectors.bench import TARGETS, check_targets, table
from mlmd_plugins.detectors.commands import run_bench, setup_bench
from mlmd_plugins.detectors.learned.model import Detector
from mlmd_plugins.detectors.learned.train import TrainConfig, save_weights
from mlmd_plugins.synthetic.dataset import write_detection

from tests.test_detect_scenes import sim_cell


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return write_detection(tmp_path_factory.mktemp("det"), 4, seed=3, cell=sim_cell(), progress=False)


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    setup_bench(parser)
    return parser.parse_args(list(argv))


def _weights(tmp_path: Path, per_class: int) -> Path:
    names = tuple(sim_cell().classes)
    path = tmp_path / f"n{per_class}.pt"
    cfg = TrainConfig(data="-", out="-", size=160, limit=per_class * len(names))
    save_weights(Detector(len(names), width=8), names, cfg, path)
    return path


def test_bench_reports_every_detector_and_regime_by_lighting(data, tmp_path, capsys) -> None:
    out = tmp_path / "bench.json"
    w5, w20 = _weights(tmp_path, 5), _weights(tmp_path, 20)
    args = _args(
        str(data), "--weights", f"n5={w5}", "--weights", f"n20={w20}", "--json", str(out), "--note", "seed 3"
    )
    assert run_bench(args) == 0
    report = json.loads(out.read_text())
    assert report["note"] == "seed 3" and report["images"] == 4 == sum(report["lighting"].values())
    assert min(report["lighting"].values()) >= 1
    assert report["machine"]["cores"] >= 1 and report["threads"] == 2
    assert report["yolov8n"] == {"params_m": 3.2, "gflops_640": 8.7}
    assert set(report["detectors"]) == {"opencv", "learned:n5", "learned:n20"}
    for entry in report["detectors"].values():
        for cond in ("bright", "dim"):
            c = entry[cond]
            assert c["images"] == report["lighting"][cond]
            assert 0.0 <= c["map50_95"] <= c["map50"] <= 1.0
            assert set(c["per_class_ap50"]) <= set(sim_cell().classes)
            assert c["latency_ms"]["mean"] > 0
            assert {"mean", "p95", "max", "n"} <= set(c["centre_error_mm"]) | set(c["height_error_mm"])
        assert "all_met" in entry["targets"]
        assert entry["cpu_steal"] is None or 0.0 <= entry["cpu_steal"] <= 1.0
    opencv = report["detectors"]["opencv"]
    assert opencv["training_images"] == 0 and "training-free" in opencv["note"]
    assert opencv["bright"]["map50"] > 0.5  # a real detector on real renders
    assert opencv["all"]["centre_error_mm"]["mean"] < 2.0
    n5, n20 = report["detectors"]["learned:n5"], report["detectors"]["learned:n20"]
    assert (n5["images_per_class"], n20["images_per_class"]) == (5, 20)
    assert n5["params_m"] > 0 and n5["gflops_640"] > n5["gflops_at_input"]
    assert any("map50>=0.95" in k for k in n5["targets"]) and any("map50>=0.99" in k for k in n20["targets"])
    printed = capsys.readouterr().out
    assert "learned:n20" in printed and "dim" in printed and "YOLOv8n" in printed


def test_bad_arguments_name_what_is_wrong(data, tmp_path, capsys) -> None:
    assert run_bench(_args(str(data), "--weights", "no-equals-sign")) == 2
    assert "LABEL=PATH" in capsys.readouterr().err
    assert run_bench(_args(str(tmp_path / "none.yaml"), "--skip-opencv")) == 2
    assert "none.yaml" in capsys.readouterr().err


def _entry(map50: float, centre: float, height: float, ms: float) -> dict:
    cond = {
        "map50": map50,
        "centre_error_mm": {"mean": centre},
        "height_error_mm": {"mean": height},
    }
    return {"bright": cond, "dim": dict(cond), "all": {"latency_ms": {"mean": ms}}}


def test_targets_follow_the_issue() -> None:
    good = _entry(0.995, 0.5, 0.3, 20.0)
    assert check_targets(good, 20)["all_met"] and check_targets(good, None)["all_met"]
    assert not check_targets(_entry(0.985, 0.5, 0.3, 20.0), 20)["all_met"]
    assert not check_targets(_entry(0.995, 2.5, 0.3, 20.0), None)["all_met"]
    assert not check_targets(_entry(0.995, 0.5, 0.3, TARGETS["latency_ms"] + 1), 20)["all_met"]
    # 5 images per class: mAP@0.5 >= 0.95 is the target
    assert check_targets(_entry(0.96, 5.0, 5.0, 20.0), 5)["all_met"]
    dim_only = _entry(0.96, 0.5, 0.3, 20.0)
    dim_only["dim"]["map50"] = 0.90
    assert check_targets(dim_only, 5) == {
        "bright_map50>=0.95": True,
        "dim_map50>=0.95": False,
        "latency_ms<40.0": True,
        "all_met": False,
    }


def test_table_lists_each_lighting_and_missed_targets() -> None:
    entry = _entry(0.9, 1.0, 1.0, 10.0)
    for cond in ("bright", "dim"):
        entry[cond].update({"map50_95": 0.8, "per_class_ap50": {"square": 0.9}, "latency_ms": {"mean": 10.0}})
    entry["targets"] = check_targets(entry, 20)
    entry.update({"cpu_steal": 0.25, "gflops_at_input": 1.02, "input_size": 512})
    text = table({"detectors": {"learned:x": {**entry, "images_per_class": 20, "weights": "w"}}})
    assert text.count("learned:x") == 2 and "missed bright_map50>=0.99" in text
    assert "hypervisor while timing: 25%" in text and "1.02@512" in text
