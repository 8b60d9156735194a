"""Pretraining on an activity folder, and a classifier started from its backbone."""

from __future__ import annotations

import csv
import json

import pytest
import torch
from mlmd_plugins.vcm import training_items
from mlmd_plugins.vcm.dataset import Augment
from mlmd_plugins.vcm.model import TimeSformer, VcmConfig
from mlmd_plugins.vcm.pretraining import (
    load_backbone,
    multi_head_loss,
    save_backbone,
    scan_activity,
    split_activity,
)
from mlmd_plugins.vcm.ship import sha256, ship
from mlmd_plugins.vcm.toy import write_toy_dataset, write_toy_video
from mlmd_plugins.vcm.train import TrainSettings, train

from mlmd.components import StageError

HEADS = {"motion": 5, "dim": 2}
TINY = VcmConfig(frames=4, image_size=32, dim=48, depth=2, heads=2)


def _activity_folder(root, n=20):
    """Toy videos as an activity folder: their motion and whether they are dim are the
    attributes (the network must read both from the frames)."""
    root.mkdir(parents=True)
    rows = []
    for i in range(n):
        kind, dim = i % 5, (i // 5) % 2
        name = f"a{i:03d}.mp4"
        write_toy_video(root / name, kind, 100 + i, size=48, dim=bool(dim))
        rows.append({"path": name, "lighting": "dim" if dim else "bright", "motion": kind, "dim": dim})
    (root / "attributes.json").write_text(json.dumps(HEADS))
    with (root / "manifest_0.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return root


@pytest.fixture(scope="module")
def activity(tmp_path_factory):
    return _activity_folder(tmp_path_factory.mktemp("act") / "activity")


def test_an_activity_folder_is_read_with_its_heads_and_split(activity):
    items, heads = scan_activity(activity)
    assert heads == HEADS and len(items) == 20
    assert items[3].label == (3, 0) and items[7].lighting == "dim"
    tr, val = split_activity(items, 0.2, 0)
    assert len(val) == 4 and not {it.path for it in tr} & {it.path for it in val}


def test_a_bad_manifest_value_is_named_by_file_line_and_column(tmp_path, activity):
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "attributes.json").write_text(json.dumps(HEADS))
    (bad / "a.mp4").write_bytes((activity / "a000.mp4").read_bytes())
    (bad / "manifest.csv").write_text("path,lighting,motion,dim\na.mp4,bright,7,0\n")
    with pytest.raises(StageError, match=r"manifest.csv:2: column 'motion': expected 0 to 4, got 7"):
        scan_activity(bad)
    (bad / "manifest.csv").write_text("path,lighting,motion\na.mp4,bright,1\n")
    with pytest.raises(StageError, match=r"column 'dim': expected an integer"):
        scan_activity(bad)
    (bad / "attributes.json").unlink()
    with pytest.raises(StageError, match=r"attributes\.json: not found"):
        scan_activity(bad)


def test_the_heads_loss_is_the_mean_of_each_heads_cross_entropy():
    logits = torch.tensor([[4.0, 0, 0, 0, 0, 0.0, 3.0]])
    right = multi_head_loss(logits, torch.tensor([[0, 1]]), list(HEADS.values()))
    wrong = multi_head_loss(logits, torch.tensor([[2, 0]]), list(HEADS.values()))
    assert float(right) < 0.1 < 3.0 < float(wrong)


def test_pretraining_learns_the_attributes_and_a_classifier_starts_from_its_backbone(activity, tmp_path):
    items, heads = scan_activity(activity)
    tr, val = split_activity(items, 0.2, 0)
    model_cfg = VcmConfig(**{**TINY.to_dict(), "num_classes": sum(heads.values())})
    # no turns or mirrors, little light change: they would hide the toy's attributes
    still = Augment(flip=False, rotate=False, exposure=(0.95, 1.05), gamma=(1.0, 1.0), gain=(1.0, 1.0))
    settings = TrainSettings(
        model=model_cfg, epochs=16, batch_size=8, lr=2e-3, targets="activity", augment=still
    )
    metrics = train(tr, val, settings, tmp_path / "pre", progress=False, log=lambda s: None, heads=heads)
    losses = [h["train_loss"] for h in metrics["history"]]
    assert losses[-1] < 0.7 * losses[0]
    assert set(metrics["validation"]["accuracy_by_head"]) == set(HEADS)
    backbone = tmp_path / "pre" / "backbone.pt"
    assert backbone.is_file() and not (tmp_path / "pre" / "vcm.pt").exists()
    saved = torch.load(backbone, weights_only=True)["state_dict"]

    toy = write_toy_dataset(tmp_path / "toy", 4, size=48)
    ftr, fval = training_items(toy, None, 0.25, 0)
    fine = TrainSettings(model=TINY, epochs=1, batch_size=8, lr=1e-9, warmup_epochs=1, init=str(backbone))
    train(ftr, fval, fine, tmp_path / "fine", progress=False, log=lambda s: None)
    tuned = torch.load(tmp_path / "fine" / "vcm.pt", weights_only=True)["state_dict"]
    # the run says what it started from, and shipping it carries that into the manifest
    shipped = ship(tmp_path / "fine", tmp_path / "weights")
    assert shipped["pretraining"]["sha256"] == sha256(backbone)
    assert shipped["pretraining"]["data"]["train"] == len(tr)
    # at a negligible rate the classifier's body is the backbone's (the stem's batch-norm
    # statistics follow the new data whatever the rate); its head is new
    body = [k for k in saved if not k.startswith("head.") and "running_" not in k and "num_batches" not in k]
    assert body and all(torch.allclose(tuned[k], saved[k], atol=1e-5) for k in body)
    assert tuned["head.weight"].shape[0] == 5 and saved["head.weight"].shape[0] == 7


def test_a_backbone_of_another_network_is_refused_by_name(tmp_path):
    save_backbone(
        TimeSformer(VcmConfig(**{**TINY.to_dict(), "num_classes": 7})), HEADS, tmp_path / "b.pt", {}
    )
    other = TimeSformer(VcmConfig(**{**TINY.to_dict(), "dim": 64}))
    with pytest.raises(StageError, match=r"differs.*dim: backbone 48, here 64"):
        load_backbone(other, tmp_path / "b.pt")
    torch.save({"state_dict": {}}, tmp_path / "x.pt")
    with pytest.raises(StageError, match="not a backbone file"):
        load_backbone(other, tmp_path / "x.pt")
    with pytest.raises(StageError, match="not found"):
        load_backbone(other, tmp_path / "none.pt")


def _train_command(argv: list[str]) -> int:
    import argparse

    from mlmd_plugins.vcm import run_train, setup_train

    parser = argparse.ArgumentParser()
    setup_train(parser)
    return run_train(parser.parse_args(argv))


def test_the_command_pretrains_then_fine_tunes_from_the_backbone(activity, tmp_path, capsys):
    tiny = ["--frames", "4", "--size", "32", "--dim", "48", "--depth", "2", "--heads", "2", "--quiet"]
    pre = tmp_path / "pre"
    assert _train_command([str(activity), "--pretrain", "--out", str(pre), "--epochs", "1", *tiny]) == 0
    assert "pretrained on 16 activity videos, validated on 4" in capsys.readouterr().out
    toy = write_toy_dataset(tmp_path / "toy", 2, size=48)
    fine = [str(toy), "--out", str(tmp_path / "fine"), "--epochs", "1", *tiny]
    assert _train_command([*fine, "--init", str(pre / "backbone.pt")]) == 0
    metrics = json.loads((tmp_path / "fine" / "metrics.json").read_text())
    assert metrics["settings"]["init"] == str(pre / "backbone.pt") and "init" in metrics
    # a network unlike the backbone's, or a per-type count for an activity folder, is refused
    assert _train_command([*fine, "--dim", "64", "--restart", "--init", str(pre / "backbone.pt")]) == 2
    assert "differs (dim: backbone 48, here 64)" in capsys.readouterr().err
    assert _train_command([str(activity), "--pretrain", "--per-type", "3", "--out", str(pre)]) == 2
    assert "--per-type" in capsys.readouterr().err
