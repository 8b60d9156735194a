"""``mlmd bench vcm`` end to end on toy videos with tiny weights (the real run is long)."""

from __future__ import annotations

import argparse
import json

import pytest
from mlmd_plugins.vcm import training_items
from mlmd_plugins.vcm.bench import by_frame_rate, run_bench, setup_bench, threshold_sweep
from mlmd_plugins.vcm.model import VcmConfig
from mlmd_plugins.vcm.toy import write_toy_dataset
from mlmd_plugins.vcm.train import TrainSettings, train


@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    root = write_toy_dataset(tmp_path_factory.mktemp("train"), 4, size=48)
    tr, val = training_items(root, None, 0.25, 0)
    out = tmp_path_factory.mktemp("run")
    settings = TrainSettings(model=VcmConfig(frames=4, image_size=32, dim=32, depth=1, heads=2), epochs=1)
    train(tr, val, settings, out, progress=False, log=lambda s: None)
    return out / "vcm.pt"


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    setup_bench(parser)
    return parser.parse_args(list(argv))


def test_bench_reports_accuracy_by_lighting_size_and_latency(weights, tmp_path, capsys):
    test = write_toy_dataset(tmp_path / "test", 2, seed=7, size=48)
    report_path = tmp_path / "bench.json"
    args = _args("--test", str(test), "--weights-s", str(weights), "--weights-n", str(weights))
    args.runs, args.json, args.quiet = 3, report_path, True
    assert run_bench(args) == 0
    report = json.loads(report_path.read_text())
    for regime in ("S", "N"):
        t = report["regimes"][regime]["test"]
        assert t["videos"] == 10 and t["videos_bright"] == 5 and t["videos_dim"] == 5
        assert 0.0 <= t["accuracy_bright"] <= 1.0 and 0.0 <= t["accuracy_dim"] <= 1.0
        assert set(t["recall"]) == set(t["recall_dim"])
        assert (
            0.0 <= t["held_for_operator"] <= 1.0 and t["wrong_and_not_held"] <= 1.0 - t["held_for_operator"]
        )
        assert report["regimes"][regime]["place_scales"] == [192]  # the toy weights' head reads at 192
        rates = t["by_frame_rate"]
        assert sum(r["videos"] for r in rates.values()) == t["videos"]
        right = sum(r["accuracy"] * r["videos"] for r in rates.values())
        assert right == pytest.approx(t["accuracy"] * t["videos"])
        sweep = {r["threshold"]: r for r in t["threshold_sweep"]}
        assert sweep[0.6]["held"] == round(t["held_for_operator"] * t["videos"])
        assert sweep[0.6]["wrong_and_not_held"] == round(t["wrong_and_not_held"] * t["videos"])
    assert report["model"]["parameters"] > 0 and report["model"]["flops"] > 0
    assert report["paper"]["parameters"] == pytest.approx(121.4e6)
    lat = report["latency"]
    assert lat["runs"] == 3 and 0 < lat["decode_median_ms"] <= lat["median_ms"] * 2
    assert lat["cpu_steal"] is None or 0.0 <= lat["cpu_steal"] <= 1.0
    before, after = lat["python_speed_before_after"]  # the machine's speed around the timing
    assert before > 0 and after > 0
    assert "cores" in report["machine"] and report["views"] == 1
    out = capsys.readouterr().out
    assert f"machine speed {before} / {after} k loops/s before / after" in out
    assert "MLM(S)" in out and "GFLOPs" in out


def test_bench_refuses_to_train_on_its_test_set(tmp_path, capsys):
    data = write_toy_dataset(tmp_path / "d", 1, size=32)
    args = _args("--test", str(data), "--train", str(data))
    args.quiet = True
    assert run_bench(args) == 2
    assert "same dataset" in capsys.readouterr().err


def test_accuracy_is_reported_at_each_frame_rate():
    rates = by_frame_rate([15.0, 30.0, 15.0, 24.0, 30.0], [True, False, False, True, True])
    assert list(rates) == ["15", "24", "30"]
    assert rates["15"] == {"videos": 2, "accuracy": 0.5} and rates["24"] == {"videos": 1, "accuracy": 1.0}


def test_threshold_sweep_counts_held_and_wrong_unheld_demos():
    conf = [0.95, 0.65, 0.55, 0.45, 0.75]
    right = [True, False, True, False, False]
    rows = {r["threshold"]: (r["held"], r["wrong_and_not_held"]) for r in threshold_sweep(conf, right)}
    assert rows[0.5] == (1, 2)  # 0.45 held; 0.65 and 0.75 wrong and acted on
    assert rows[0.6] == (2, 2)
    assert rows[0.7] == (3, 1)
    assert rows[0.9] == (4, 0)


def test_the_latency_demo_is_the_test_video_nearest_5_s_whatever_its_type(tmp_path):
    from mlmd_plugins.vcm.bench import _nearest_5s
    from mlmd_plugins.vcm.dataset import scan
    from mlmd_plugins.vcm.toy import write_toy_video

    # 64 videos of the first type (in scanning order) at 10 s, then one of another at 5 s
    (tmp_path / "follow_motion").mkdir()
    for i in range(64):
        write_toy_video(tmp_path / "follow_motion" / f"v{i:02d}.mp4", 2, i, frames=40, size=32, fps=4.0)
    (tmp_path / "simple_manipulation").mkdir()
    write_toy_video(tmp_path / "simple_manipulation" / "short.mp4", 0, 99, frames=20, size=32, fps=4.0)
    items = scan(tmp_path)
    assert items[-1].path.name == "short.mp4"
    assert _nearest_5s(items).name == "short.mp4"
