"""The shipped weights of the embedded default: the manifest describes the file."""

from __future__ import annotations

import json

import pytest
import torch
from mlmd_plugins.vcm.changes import PLACE_SCALES
from mlmd_plugins.vcm.classifier import DEFAULT_WEIGHTS, load_weights
from mlmd_plugins.vcm.model import TimeSformer, VcmConfig, count_flops, count_parameters
from mlmd_plugins.vcm.ship import MAX_BYTES, manifest_path, sha256

from mlmd.model import VIDEO_TYPES

MANIFEST = DEFAULT_WEIGHTS.parent / "manifest.json"


@pytest.fixture(scope="module")
def manifest():
    return json.loads(MANIFEST.read_text())


def test_manifest_matches_the_shipped_file(manifest):
    assert DEFAULT_WEIGHTS.stat().st_size == manifest["bytes"] <= MAX_BYTES
    assert sha256(DEFAULT_WEIGHTS) == manifest["sha256"]


def test_manifest_says_how_the_weights_were_made(manifest):
    assert manifest["command"].startswith("mlmd train vcm ")
    assert f"--seed {manifest['seed']}" in manifest["command"]
    assert manifest["data"]["train"] > 0 and manifest["data"]["val"] > 0
    assert 0.0 <= manifest["validation"]["accuracy"] <= 1.0
    assert set(manifest["validation"]["recall"]) == set(VIDEO_TYPES)


def test_shipped_weights_load_with_the_manifest_config_and_temperature(manifest):
    loaded = load_weights(DEFAULT_WEIGHTS)
    cfg = VcmConfig.from_dict(manifest["model"])
    assert loaded.config == cfg
    assert loaded.classes == VIDEO_TYPES
    assert loaded.temperature == pytest.approx(manifest["temperature"])
    assert count_parameters(TimeSformer(cfg)) == manifest["parameters"]
    assert count_flops(cfg) == manifest["flops"]
    with torch.inference_mode():
        out = loaded.model(torch.zeros(1, cfg.frames, 3, cfg.image_size, cfg.image_size))
    assert out.shape == (1, len(VIDEO_TYPES)) and torch.isfinite(out).all()


def test_shipped_benchmark_was_run_on_the_shipped_weights(manifest):
    bench = json.loads((DEFAULT_WEIGHTS.parent / "bench.json").read_text())
    assert bench["regimes"]["N"]["weights_sha256"] == manifest["sha256"]
    assert bench["test_set"]["videos"] >= 300
    assert bench["model"]["parameters"] == manifest["parameters"]
    assert bench["latency"]["runs"] >= 20


def test_shipped_small_regime_weights_match_their_manifest_and_the_benchmark():
    small = DEFAULT_WEIGHTS.parent / "vcm_s.pt"
    m = json.loads(manifest_path(small).read_text())
    assert m["file"] == "vcm_s.pt" and small.stat().st_size == m["bytes"] <= MAX_BYTES
    assert sha256(small) == m["sha256"]
    assert "--per-type 10" in m["command"] and f"--seed {m['seed']}" in m["command"]
    assert sum(m["data"]["train_by_type"].values()) + sum(m["data"]["val_by_type"].values()) == 50
    loaded = load_weights(small)
    assert loaded.config == VcmConfig.from_dict(m["model"])
    assert loaded.temperature == pytest.approx(m["temperature"])
    bench = json.loads((DEFAULT_WEIGHTS.parent / "bench.json").read_text())
    assert bench["regimes"]["S"]["weights_sha256"] == m["sha256"]


def _shipped(name: str):
    """A shipped file's manifest and the file loaded."""
    weights = DEFAULT_WEIGHTS.parent / name
    return json.loads(manifest_path(weights).read_text()), load_weights(weights)


@pytest.mark.parametrize("name", ["vcm.pt", "vcm_s.pt"])
def test_shipped_changes_heads_are_described_with_the_network_they_were_added_to(name):
    m, loaded = _shipped(name)
    assert (loaded.changes is not None) == ("changes_head" in m)
    if loaded.changes is None:
        return
    assert list(loaded.pool_weights) == pytest.approx(m["changes_head"]["pool_weights"])
    assert count_parameters(loaded.changes) == m["changes_head"]["parameters"]
    # the sizes its head reads START and END at: the file's, the manifest's and its command's
    scales = loaded.changes.place_scales
    assert list(scales) == m["changes_head"]["place_scales"]
    assert scales == PLACE_SCALES or f"--place-scales {','.join(map(str, scales))}" in m["command"]
    # the network came from an earlier file: its hash and how it was made are kept
    base = m["base"]
    assert len(base["sha256"]) == 64 and base["sha256"] != m["sha256"]
    assert base["manifest"]["command"].startswith("mlmd train vcm ")
    assert base["manifest"]["sha256"] == base["sha256"]
    assert m["validation_timesformer"]["videos"] == m["validation"]["videos"]


@pytest.mark.parametrize("name", ["vcm.pt", "vcm_s.pt"])
def test_shipped_objects_heads_are_described_and_were_benchmarked_reading_the_objects(name):
    m, loaded = _shipped(name)
    assert (loaded.objects is not None) == ("objects_head" in m)
    if loaded.objects is None:
        return
    assert list(loaded.objects_pool_weights) == pytest.approx(m["objects_head"]["pool_weights"])
    assert count_parameters(loaded.objects) == m["objects_head"]["parameters"]
    # the cell whose detector read the training demos: in the command, and the bench's own
    cell = m["objects_head"]["cell"]
    assert f"--cell {cell}" in m["command"]
    bench = json.loads((DEFAULT_WEIGHTS.parent / "bench.json").read_text())
    assert bench["objects_cell"] == cell
    regime = "S" if name == "vcm_s.pt" else "N"
    assert bench["regimes"][regime]["objects_offered"] is True
    assert m["validation_without_objects"]["videos"] == m["validation"]["videos"]
