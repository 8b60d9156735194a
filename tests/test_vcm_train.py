"""Datasets, augmentation and training: loss falls, a killed run resumes, files come out."""

from __future__ import annotations

import dataclasses
import itertools
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from mlmd_plugins.vcm import training_items
from mlmd_plugins.vcm.calibration import expected_calibration_error, fit_pool_weights, fit_temperature
from mlmd_plugins.vcm.dataset import (
    Augment,
    augment_frames,
    cached_clip,
    scan,
    split,
    subsample,
    train_indices,
)
from mlmd_plugins.vcm.model import TimeSformer, VcmConfig
from mlmd_plugins.vcm.toy import write_toy_dataset
from mlmd_plugins.vcm.train import MIN_CALIBRATION_VIDEOS, TrainSettings, lr_factor, param_groups, train
from mlmd_plugins.vcm.video import normalise

from mlmd.components import StageError

TINY = VcmConfig(frames=4, image_size=32, dim=48, depth=2, heads=2)


def test_scan_reads_class_folders_and_manifest(toy):
    items = scan(toy)
    assert len(items) == 30
    assert {it.lighting for it in items} == {"bright", "dim"}
    assert all(it.path.parent.name == it.video_type for it in items)


def test_scan_rejects_a_folder_that_is_not_a_video_type(tmp_path, toy):
    (tmp_path / "juggling").mkdir()
    (tmp_path / "juggling" / "a.mp4").write_bytes((toy / "rearrange" / "toy_000.mp4").read_bytes())
    with pytest.raises(StageError, match=r"juggling.*expected one of"):
        scan(tmp_path)


def test_subsample_and_split_are_balanced_over_types_and_lighting(toy):
    items = subsample(scan(toy), 4, seed=0)
    assert len(items) == 20
    for vt in {it.video_type for it in items}:
        lights = [it.lighting for it in items if it.video_type == vt]
        assert lights.count("bright") == 2 and lights.count("dim") == 2
    train_items, val_items = split(items, 0.25, seed=0)
    assert len(val_items) == 5 and len({it.video_type for it in val_items}) == 5
    assert not {it.path for it in train_items} & {it.path for it in val_items}


def test_manifest_test_rows_are_held_out_of_training(tmp_path):
    root = write_toy_dataset(tmp_path / "d", 2, size=32)
    text = (root / "manifest.csv").read_text().splitlines()
    text = [line.replace(",train", ",test") if "toy_001" in line else line for line in text]
    (root / "manifest.csv").write_text("\n".join(text) + "\n")
    tr, val = training_items(root, None, 0.5, 0)
    assert len(tr) + len(val) == 5
    assert all("toy_001" not in it.path.name for it in tr + val)


def test_cached_clip_is_decoded_once(toy, tmp_path):
    video = toy / "follow_motion" / "toy_000.mp4"
    a = cached_clip(video, 16, 32, tmp_path)
    files = list(tmp_path.glob("*.npy"))
    assert a.shape == (16, 32, 32, 3) and len(files) == 1
    np.save(files[0], np.zeros_like(a))  # the second call must come from the cache
    assert not cached_clip(video, 16, 32, tmp_path).any()


def test_augmentations_keep_shape_and_dim_the_light():
    rng = np.random.default_rng(0)
    clip = np.random.default_rng(1).integers(60, 200, (8, 32, 32, 3)).astype(np.uint8)
    aug = Augment(
        exposure=(0.3, 0.3),
        contrast=(1.0, 1.0),
        gamma=(1.0, 1.0),
        noise=(0.0, 0.0),
        brightness=(0, 0),
        gain=(1, 1),
    )
    out = augment_frames(clip, rng, aug)
    assert out.shape == clip.shape and out.dtype == np.uint8
    assert 0.25 * clip.mean() < out.mean() < 0.35 * clip.mean()  # exposure 0.3: a dim room
    idx = train_indices(32, 8, rng, Augment())
    assert idx.shape == (8,) and (np.diff(idx) >= 0).all() and idx.max() < 32


def test_geometric_augmentation_turns_and_mirrors_the_whole_clip_alike():
    clip = np.zeros((3, 16, 16, 3), np.uint8)
    clip[:, 2, 12] = 200  # a mark near the top right corner, in every frame
    photometric_off = {
        "exposure": (1, 1),
        "contrast": (1, 1),
        "gamma": (1, 1),
        "gain": (1, 1),
        "noise": (0, 0),
    }
    aug = Augment(crop_scale=(1.0, 1.0), brightness=(0.0, 0.0), **photometric_off)
    corners = set()
    for seed in range(40):
        out = augment_frames(clip, np.random.default_rng(seed), aug)
        spots = [tuple(np.argwhere(out[i, :, :, 0] > 100)[0]) for i in range(3)]
        assert spots[0] == spots[1] == spots[2]  # one transform for the whole clip
        corners.add(spots[0])
    assert len(corners) == 8  # four quarter turns, each mirrored or not
    fixed = augment_frames(clip, np.random.default_rng(0), dataclasses.replace(aug, flip=False, rotate=False))
    assert fixed[0, 2, 12, 0] > 100


def test_learning_rate_warms_up_then_decays_by_cosine():
    f = [lr_factor(s, 100, 10) for s in range(100)]
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0)
    assert f[55] == pytest.approx(0.5, abs=0.02) and f[99] < 0.01
    assert all(a >= b for a, b in itertools.pairwise(f[9:]))


def test_loss_falls_when_training_from_scratch(toy):
    torch.manual_seed(0)
    items = scan(toy)
    clips = [cached_clip(it.path, 8, TINY.image_size, toy / ".cache") for it in items]
    x = torch.from_numpy(np.stack([normalise(c[::2], "clip") for c in clips]))
    y = torch.tensor([it.label for it in items])
    model = TimeSformer(TINY)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    losses = []
    for _ in range(25):
        loss = F.cross_entropy(model(x), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[0] > 1.4  # about ln 5 at the start
    assert np.mean(losses[-3:]) < 0.5 * losses[0]


def test_training_run_writes_its_files_and_resumes_after_a_kill(toy, tmp_path):
    tr, val = training_items(toy, None, 0.2, 0)
    settings = TrainSettings(model=TINY, epochs=3, batch_size=8, warmup_epochs=1, lr=2e-3)
    out = tmp_path / "run"
    # a run killed after its first epoch leaves last.pt behind ...
    train(tr, val, settings, out, progress=False, max_steps=3, log=lambda s: None)
    first = torch.load(out / "last.pt", weights_only=False)["state"]
    assert first["epoch"] == 1
    # ... and the same command carries on from it
    said = []
    metrics = train(tr, val, settings, out, progress=False, log=said.append)
    assert any(s.startswith("resumed") for s in said)
    assert metrics["epochs_run"] == 3 and len(metrics["history"]) == 3
    assert metrics["history"][0] == first["history"][0]
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["validation"]["videos"] == len(val)
    # 6 validation videos are too few to calibrate on: the network's own softmax is kept
    assert len(val) < MIN_CALIBRATION_VIDEOS
    assert saved["temperature"] == 1.0 and "fewer than" in saved["temperature_note"]
    assert set(saved["validation"]["recall"]) == {
        "simple_manipulation",
        "rearrange",
        "follow_motion",
        "same_shape",
        "pick_in_order_restore",
    }
    png = cv2.imread(str(out / "confusion.png"))
    assert png is not None and png.shape[0] > 300
    data = torch.load(out / "vcm.pt", weights_only=True)
    assert data["config"]["frames"] == TINY.frames and data["classes"][0] == "simple_manipulation"
    # a run stopped early can be finished where it is: no more epochs, exported
    early = tmp_path / "early"
    train(tr, val, settings, early, progress=False, max_steps=3, log=lambda s: None)
    done = train(tr, val, settings, early, progress=False, finish=True, log=lambda s: None)
    assert done["epochs_run"] == 1 and done["stopped_by"].startswith("finished_early")
    assert (early / "vcm.pt").is_file()
    # a different run in the same folder is refused rather than silently mixed
    with pytest.raises(ValueError, match="other settings"):
        train(tr, val, TrainSettings(model=TINY, epochs=4), out, progress=False, log=lambda s: None)


def test_a_run_saved_before_a_setting_existed_finishes_as_that_settings_default(toy, tmp_path):
    tr, val = training_items(toy, None, 0.2, 0)
    settings = TrainSettings(model=TINY, epochs=1, batch_size=8, warmup_epochs=1, lr=2e-3)
    out = tmp_path / "run"
    train(tr, val, settings, out, progress=False, log=lambda s: None)
    ck = torch.load(out / "last.pt", weights_only=False)
    # as written by an older version: no stem learning rate, no pooling choice, and an
    # optimiser whose parameter groups this version would lay out otherwise
    del ck["settings"]["stem_lr_scale"], ck["settings"]["model"]["pool"]
    ck["optimizer"]["param_groups"] = ck["optimizer"]["param_groups"][:1]
    torch.save(ck, out / "last.pt")
    said = []
    metrics = train(tr, val, settings, out, progress=False, log=said.append, finish=True)
    assert any(s.startswith("resumed") for s in said) and metrics["epochs_run"] == 1
    other = TrainSettings(model=TINY, epochs=1, batch_size=8, warmup_epochs=1, lr=2e-3, stem_lr_scale=3.0)
    with pytest.raises(ValueError, match="other settings"):
        train(tr, val, other, out, progress=False, log=lambda s: None, finish=True)


def test_a_bfloat16_run_learns_and_exports_float32_weights(toy, tmp_path):
    tr, val = training_items(toy, None, 0.2, 0)
    settings = TrainSettings(model=TINY, epochs=6, batch_size=8, lr=2e-3, precision="bfloat16")
    metrics = train(tr, val, settings, tmp_path / "run", progress=False, log=lambda s: None)
    losses = [h["train_loss"] for h in metrics["history"]]
    assert losses[-1] < losses[0]
    exported = torch.load(tmp_path / "run" / "vcm.pt", weights_only=True)["state_dict"]
    assert all(v.dtype != torch.bfloat16 for v in exported.values())
    with pytest.raises(ValueError, match="precision"):
        train(tr, val, dataclasses.replace(settings, precision="half"), tmp_path / "x", progress=False)


def test_temperature_scaling_tempers_overconfident_logits():
    gen = torch.Generator().manual_seed(0)
    labels = torch.randint(0, 5, (400,), generator=gen)
    noisy = torch.where(
        torch.rand(400, generator=gen) < 0.3, torch.randint(0, 5, (400,), generator=gen), labels
    )
    logits = F.one_hot(noisy, 5).double() * 8.0  # 70-ish % right but sure of itself
    t = fit_temperature(logits, labels)
    assert t > 2.0
    before = expected_calibration_error(F.softmax(logits, 1), labels)
    after = expected_calibration_error(F.softmax(logits / t, 1), labels)
    assert after < 0.5 * before


def test_the_expert_right_where_the_other_is_wrong_gets_the_larger_pool_weight():
    gen = torch.Generator().manual_seed(1)
    labels = torch.randint(0, 5, (200,), generator=gen)
    wrong = (labels + 1) % 5
    often_wrong = torch.where(torch.rand(200, generator=gen) < 0.3, wrong, labels)
    network = F.log_softmax(F.one_hot(often_wrong, 5).double() * 3.0, 1)
    head = F.log_softmax(F.one_hot(labels, 5).double() * 1.0 + 0.3 * torch.randn(200, 5, generator=gen), 1)
    a, b = fit_pool_weights(network, head, labels)
    assert b > a
    fused = (a * network + b * head).argmax(1)
    assert (fused == labels).float().mean() > (network.argmax(1) == labels).float().mean()


def test_validation_all_right_does_not_sharpen_the_pool_beyond_its_experts():
    labels = torch.arange(5).repeat(8)
    sure = F.log_softmax(F.one_hot(labels, 5).double() * 4.0, 1)
    a, b = fit_pool_weights(sure, sure, labels)
    assert a + b <= 2.0 + 1e-9  # the temperature stays at 1 or above


def test_every_model_option_of_the_command_reaches_the_settings():
    import argparse

    from mlmd_plugins.vcm import settings_from_args, setup_train

    parser = argparse.ArgumentParser()
    setup_train(parser)
    argv = [
        "data",
        "--out",
        "o",
        "--stem",
        "linear",
        "--motion",
        "none",
        "--dropout",
        "0.2",
        "--drop-path",
        "0.3",
    ]
    s = settings_from_args(parser.parse_args([*argv, "--dim", "64", "--heads", "2", "--frames", "6"]))
    assert (s.model.stem, s.model.motion, s.model.dropout, s.model.drop_path) == ("linear", "none", 0.2, 0.3)
    assert (s.model.dim, s.model.heads, s.model.frames) == (64, 2, 6)
    s = settings_from_args(
        parser.parse_args(
            [
                *argv[:3],
                "--stem",
                "cnn",
                "--pool",
                "cls+mean",
                "--stem-lr-scale",
                "4",
                "--photometric",
                "mild",
            ]
        )
    )
    assert (s.model.stem, s.model.pool, s.stem_lr_scale) == ("cnn", "cls+mean", 4.0)
    low = settings_from_args(parser.parse_args([*argv[:3], "--precision", "bfloat16"]))
    assert low.precision == "bfloat16"
    assert s.augment.exposure[0] > TrainSettings().augment.exposure[0]  # milder dimming
    defaults = settings_from_args(parser.parse_args(["data", "--out", "o"]))
    assert defaults == TrainSettings()  # the command's defaults are the library's


def test_the_stem_learns_at_its_own_rate_and_norms_are_not_decayed():
    model = TimeSformer(TINY)
    settings = TrainSettings(model=TINY, lr=1e-3, stem_lr_scale=5.0, weight_decay=0.05)
    groups = param_groups(model, settings)
    stem = {id(p) for p in model.patch_embed.parameters()}
    assert sum(len(g["params"]) for g in groups) == len(list(model.parameters()))
    for g in groups:
        in_stem = {id(p) in stem for p in g["params"]}
        assert len(in_stem) == 1  # a group is all stem or all not
        assert g["lr_scale"] == (5.0 if in_stem.pop() else 1.0)
        if g["weight_decay"]:
            assert all(p.ndim >= 2 for p in g["params"])
    assert groups[0]["lr_scale"] == 1.0 and groups[0]["weight_decay"] == 0.05
    no_decay = {id(p) for g in groups if not g["weight_decay"] for p in g["params"]}
    assert id(model.pos_embed) in no_decay and id(model.norm.weight) in no_decay


def test_a_frozen_stem_stays_put_while_the_blocks_learn(toy, tmp_path):
    tr, val = training_items(toy, None, 0.25, 0)
    settings = TrainSettings(model=TINY, epochs=1, stem_lr_scale=0.0, seed=0)
    torch.manual_seed(settings.seed)
    start = TimeSformer(TINY).state_dict()
    train(tr, val, settings, tmp_path, progress=False, log=lambda s: None, max_steps=2)
    after = torch.load(tmp_path / "last.pt", weights_only=False)["model"]
    assert torch.equal(after["patch_embed.0.weight"], start["patch_embed.0.weight"])  # the train loop's rate
    assert not torch.equal(after["blocks.0.attn.qkv.weight"], start["blocks.0.attn.qkv.weight"])


def _head_flag_is_read_and_checked(capsys, flag, good, bad_values, conflict, read):
    """``flag good`` reaches the settings as ``read`` gives it, each of ``bad_values`` is
    refused naming the flag, and with ``conflict`` (no head) the run is refused before any work."""
    import argparse

    from mlmd_plugins.vcm import run_train, settings_from_args, setup_train

    parser = argparse.ArgumentParser()
    setup_train(parser)
    settings = settings_from_args(parser.parse_args(["data", "--out", "o", flag, good]))
    for bad in bad_values:
        with pytest.raises(SystemExit):
            parser.parse_args(["data", "--out", "o", flag, bad])
        assert flag in capsys.readouterr().err
    assert run_train(parser.parse_args(["data", "--out", "o", conflict, flag, good])) == 2
    assert flag in capsys.readouterr().err
    return read(settings), settings_from_args(parser.parse_args(["data", "--out", "o"]))


def test_the_place_sizes_of_the_command_reach_the_settings_and_bad_ones_are_named(capsys):
    read, default = _head_flag_is_read_and_checked(
        capsys, "--place-scales", "256,320", ("256,8", "256,x", ""), "--no-changes", lambda s: s.place_scales
    )
    assert read == (256, 320) and default.place_scales == (192,)


def test_the_head_members_of_the_command_reach_the_settings_and_bad_ones_are_named(capsys):
    from mlmd_plugins.vcm.changes import MEMBERS

    read, default = _head_flag_is_read_and_checked(
        capsys, "--head-members", "3", ("0", "-2", "x"), "--pretrain", lambda s: s.head_members
    )
    assert read == 3 and default.head_members == MEMBERS


def test_the_objects_cell_of_the_command_reaches_the_settings_and_a_bad_one_is_said_first(capsys, tmp_path):
    cell = str(
        Path(__file__).resolve().parent.parent / "plugins" / "vcm" / "weights" / "render_cell_320.yaml"
    )
    read, default = _head_flag_is_read_and_checked(
        capsys, "--cell", cell, (), "--no-changes", lambda s: s.objects_cell
    )
    assert read == cell and default.objects_cell == ""
    import argparse

    from mlmd_plugins.vcm import run_train, setup_train

    parser = argparse.ArgumentParser()
    setup_train(parser)
    missing = tmp_path / "no_such_cell.yaml"
    # refused before any video is read or any step trained: the data folder does not exist either
    assert (
        run_train(
            parser.parse_args(
                [str(tmp_path / "no_data"), "--out", str(tmp_path / "o"), "--cell", str(missing)]
            )
        )
        == 2
    )
    assert "no_such_cell.yaml" in capsys.readouterr().err
