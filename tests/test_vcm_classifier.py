"""The vcm classifier plugin: task mapping, calibrated probabilities, settings errors."""

from __future__ import annotations

import json

import pytest
from mlmd_plugins.vcm import training_items
from mlmd_plugins.vcm.classifier import VIEWS, VcmClassifier, native_bfloat16, resolved_precision, view
from mlmd_plugins.vcm.model import Bfloat16Stem, VcmConfig
from mlmd_plugins.vcm.ship import manifest_path, sha256, ship
from mlmd_plugins.vcm.toy import write_toy_dataset
from mlmd_plugins.vcm.train import TrainSettings, train
from mlmd_plugins.vcm.video import probe

from mlmd.config import ConfigError
from mlmd.model import VIDEO_TYPES, Demo, JobRequest, task_of_video_type
from mlmd.plugins import Plugins


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A tiny classifier trained on toy videos: real weights, a real temperature."""
    root = write_toy_dataset(tmp_path_factory.mktemp("toy"), 4, size=48)
    tr, val = training_items(root, None, 0.25, 0)
    out = tmp_path_factory.mktemp("run")
    # the network alone: the changes head beside it is tested in test_vcm_changes.py
    tiny = VcmConfig(frames=4, image_size=32, dim=48, depth=2, heads=2)
    settings = TrainSettings(model=tiny, epochs=2, changes=False)
    train(tr, val, settings, out, progress=False, command="mlmd train vcm toy", log=lambda s: None)
    return root, out


def _job(tmp_path, nouns=()):
    return JobRequest(job_id="j1", folder=tmp_path, nouns=tuple(nouns))


def test_novel_nouns_turn_the_shared_video_type_into_task_3(tmp_path):
    assert task_of_video_type("simple_manipulation", _job(tmp_path)) == 1
    assert task_of_video_type("simple_manipulation", _job(tmp_path, ["dax", "wug"])) == 3
    assert [task_of_video_type(v, _job(tmp_path)) for v in VIDEO_TYPES[1:]] == [2, 4, 5, 6]


def test_classify_returns_calibrated_probabilities_of_all_five_types(run, tmp_path):
    root, out = run
    clf = VcmClassifier({"weights": str(out / "vcm.pt"), "threads": 1})
    clf.configure()
    video = root / "same_shape" / "toy_000.mp4"
    count, fps = probe(video)
    demo = Demo(video=video, fps=fps, frame_count=count, width=48, height=48)
    label = clf.classify(demo, _job(tmp_path))
    assert set(label.probabilities) == set(VIDEO_TYPES)
    assert sum(label.probabilities.values()) == pytest.approx(1.0)
    assert label.video_type == max(label.probabilities, key=label.probabilities.get)
    assert label.confidence == label.probabilities[label.video_type]
    assert label.decided_by == "classifier"
    # the stored temperature is the one applied: T -> higher means flatter probabilities
    hot = VcmClassifier({"weights": str(out / "vcm.pt"), "threads": 1})
    hot.configure()
    hot.loaded.temperature *= 50
    assert max(hot.probabilities(video).values()) < max(label.probabilities.values())


def test_test_time_views_average_the_turned_and_mirrored_clip(run):
    import numpy as np
    import torch

    _, out = run
    clip = np.random.default_rng(0).integers(0, 255, (4, 32, 32, 3), dtype=np.uint8)
    x = torch.arange(16.0).reshape(1, 1, 1, 4, 4)
    assert torch.equal(view(x, 2, False), x.flip(3).flip(4))  # a half turn
    assert torch.equal(view(view(x, 1, True), 0, True), view(x, 1, False))
    assert len(set(VIEWS[8])) == 8 and VIEWS[1] == ((0, False),)
    single = VcmClassifier({"weights": str(out / "vcm.pt")})
    single.configure()
    four = VcmClassifier({"weights": str(out / "vcm.pt"), "views": 4})
    four.configure()
    p4 = four.probabilities_of(clip)
    turned = [single.probabilities_of(np.ascontiguousarray(np.rot90(clip, k, axes=(1, 2)))) for k in range(4)]
    for vt in VIDEO_TYPES:  # the mean of the four turned clips' probabilities
        assert p4[vt] == pytest.approx(np.mean([p[vt] for p in turned]), abs=1e-5)
    assert sum(p4.values()) == pytest.approx(1.0)
    with pytest.raises(ConfigError, match="views"):
        VcmClassifier({"views": 3})


def test_a_bfloat16_stem_gives_the_float32_probabilities_within_its_rounding(run):
    import numpy as np

    _, out = run
    clip = np.random.default_rng(1).integers(0, 255, (4, 32, 32, 3), dtype=np.uint8)
    exact = VcmClassifier({"weights": str(out / "vcm.pt"), "precision": "float32"})
    exact.configure()
    low = VcmClassifier({"weights": str(out / "vcm.pt"), "precision": "bfloat16"})
    low.configure()
    assert isinstance(low.loaded.model.patch_embed, Bfloat16Stem)
    assert not isinstance(exact.loaded.model.patch_embed, Bfloat16Stem)
    p, q = exact.probabilities_of(clip), low.probabilities_of(clip)
    assert sum(q.values()) == pytest.approx(1.0)
    for vt in VIDEO_TYPES:
        assert q[vt] == pytest.approx(p[vt], abs=0.02)
    assert any(q[vt] != p[vt] for vt in VIDEO_TYPES)  # it did run in another precision


def test_auto_precision_is_bfloat16_only_where_the_cpu_computes_it(tmp_path):
    amx = tmp_path / "amx"
    amx.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx512f amx_bf16 amx_tile\n")
    zen3 = tmp_path / "zen3"
    zen3.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx2\n")
    assert native_bfloat16(amx) and not native_bfloat16(zen3)
    assert not native_bfloat16(tmp_path / "absent")
    assert resolved_precision("auto") == ("bfloat16" if native_bfloat16() else "float32")
    assert resolved_precision("float32") == "float32"
    with pytest.raises(ConfigError, match="precision"):
        VcmClassifier({"precision": "half"})


def test_bad_settings_and_files_name_the_key(run, tmp_path):
    with pytest.raises(ConfigError, match="threads"):
        VcmClassifier({"threads": 0})
    with pytest.raises(ConfigError, match="unknown settings"):
        VcmClassifier({"wieghts": "x"})
    missing = VcmClassifier({"weights": str(tmp_path / "nope.pt")})
    with pytest.raises(ConfigError, match=r"nope\.pt.*not found"):
        missing.configure()
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"junk")
    with pytest.raises(ConfigError, match="not a VCM weights file"):
        VcmClassifier({"weights": str(junk)}).configure()


def test_ship_writes_a_manifest_that_matches_the_file(run, tmp_path):
    _, out = run
    m = ship(out, tmp_path / "weights", data_note="toy")
    assert m["sha256"] == sha256(tmp_path / "weights" / "vcm.pt")
    assert json.loads((tmp_path / "weights" / "manifest.json").read_text())["command"] == "mlmd train vcm toy"


def test_ship_under_another_name_keeps_the_default_and_its_manifest(run, tmp_path):
    _, out = run
    dest = tmp_path / "weights"
    default = ship(out, dest)
    small = ship(out, dest, data_note="10 per type", name="vcm_s.pt")
    assert manifest_path(dest / "vcm_s.pt") == dest / "vcm_s.manifest.json"
    assert json.loads((dest / "vcm_s.manifest.json").read_text()) == small
    assert small["file"] == "vcm_s.pt" and small["sha256"] == sha256(dest / "vcm_s.pt")
    assert json.loads((dest / "manifest.json").read_text()) == default  # untouched
    with pytest.raises(ValueError, match="plain file name"):
        ship(out, dest, name="../elsewhere.pt")


def test_plugin_registers_the_classifier_and_both_commands():
    plugins = Plugins()
    assert "vcm" in plugins.components("classifier")
    paths = {c.path for c in plugins.commands()}
    assert {("train", "vcm"), ("bench", "vcm")} <= paths


def test_activation_runs_the_network_before_the_first_job(run, tmp_path, monkeypatch):
    # torch's first passes at a new input size are several times slower than the rest:
    # they belong to the daemon's start, not to the first job
    _, out = run
    clf = VcmClassifier({"weights": str(out / "vcm.pt"), "threads": 1})
    clips = []
    real = clf.probabilities_of
    monkeypatch.setattr(
        clf, "probabilities_of", lambda clip, *rest: clips.append(clip.shape) or real(clip, *rest)
    )
    clf.activate()
    cfg = clf.loaded.config
    assert clips == [(cfg.frames, cfg.image_size, cfg.image_size, 3)] * 2
