"""Shipping trained detector weights: the file, its manifest entry, entries kept beside it."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from mlmd_plugins.detectors import ship
from mlmd_plugins.detectors.commands import _shipped
from mlmd_plugins.detectors.learned.model import Detector
from mlmd_plugins.detectors.learned.train import TrainConfig, save_weights

from tests.test_detect_scenes import sim_cell


def _run(folder: Path, per_class: int, map50_95: list[float]) -> Path:
    folder.mkdir()
    names = tuple(sim_cell().classes)
    cfg = TrainConfig(data="-", out=str(folder), size=160, seed=7, limit=per_class * len(names))
    save_weights(Detector(len(names), width=8), names, cfg, folder / "best.pt")
    lines = [{"epoch": 10 * (i + 1), "map50": m + 0.1, "map50_95": m} for i, m in enumerate(map50_95)]
    (folder / "metrics.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    return folder


def test_shipping_records_the_kept_epoch_and_keeps_other_entries(tmp_path, monkeypatch) -> None:
    monkeypatch.setattr(ship, "WEIGHTS", tmp_path / "weights")
    n20 = ship.ship(_run(tmp_path / "a", 20, [0.2, 0.6, 0.5]), "mlmd train detector A", 200)
    n5 = ship.ship(_run(tmp_path / "b", 5, [0.1, 0.3]), "mlmd train detector B", 50, name="learned_n5.pt")
    manifest = json.loads((tmp_path / "weights" / "manifest.json").read_text())["weights"]
    assert set(manifest) == {"learned.pt", "learned_n5.pt"}
    a, b = manifest["learned.pt"], manifest["learned_n5.pt"]
    assert a["validation"]["epoch"] == 20 and a["validation_last"]["epoch"] == 30  # best.pt's epoch
    assert a["command"] == "mlmd train detector A" and a["seed"] == 7 and a["train_images"] == 200
    assert a["sha256"] == hashlib.sha256(n20.read_bytes()).hexdigest() and a["bytes"] == n20.stat().st_size
    assert b["train"]["limit"] == 50 and b["sha256"] == hashlib.sha256(n5.read_bytes()).hexdigest()
    # the bench's default: every shipped file, the detector's default first
    assert list(_shipped(tmp_path / "weights")) == ["learned", "learned_n5"]


def test_a_file_with_a_refiner_records_the_refiners_training(tmp_path, monkeypatch) -> None:
    import torch
    from mlmd_plugins.detectors.learned.refine import RefineConfig, Refiner

    monkeypatch.setattr(ship, "WEIGHTS", tmp_path / "weights")
    run = _run(tmp_path / "r", 20, [0.4, 0.5])
    state = torch.load(run / "best.pt", weights_only=False)
    refiner = Refiner(len(state["names"]), width=4)
    cfg = RefineConfig(data="-", detector="-", out=str(run), seed=3)
    state["refiner"] = {"model": refiner.state_dict(), "width": 4, "train": cfg.__dict__, "validation": {}}
    torch.save(state, run / "best.pt")
    lines = [{"epoch": 1, "accuracy": 0.5, "kept": True}, {"epoch": 2, "accuracy": 0.9, "kept": True}]
    lines.append({"epoch": 3, "accuracy": 0.8})
    (run / "refiner_metrics.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    ship.ship(run, "mlmd train detector A && mlmd train refiner B", 200)
    entry = json.loads((tmp_path / "weights" / "manifest.json").read_text())["weights"]["learned.pt"]
    assert entry["validation"]["epoch"] == 20  # the detector's own kept epoch
    assert entry["refiner"]["validation"]["epoch"] == 2 and entry["refiner"]["epochs_run"] == 3
    assert entry["refiner"]["train"]["seed"] == 3
    assert entry["refiner"]["parameters"] == sum(p.numel() for p in refiner.parameters())
