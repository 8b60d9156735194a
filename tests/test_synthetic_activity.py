"""`mlmd synth activity`: random carries with their attributes, for pretraining the VCM."""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
from mlmd_plugins import synthetic
from mlmd_plugins.synthetic.activity import ATTRIBUTES, random_activity
from mlmd_plugins.synthetic.scene import REACH_X, REACH_Y, is_inside
from mlmd_plugins.vcm.pretraining import scan_activity

SMALL_CELL = Path(__file__).resolve().parent.parent / "plugins" / "vcm" / "weights" / "render_cell_320.yaml"


def _synth(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    synthetic.setup_synth(parser)
    return synthetic.run_synth(parser.parse_args(argv))


def test_an_activitys_attributes_are_those_of_its_carries_and_take_every_value():
    seen = {name: set() for name in ATTRIBUTES}
    for seed in range(300):
        layout, attrs = random_activity(np.random.default_rng(seed))
        objects = {o.id: o for o in layout.objects}
        moved = [t.object_id for t in layout.transfers]
        assert attrs["carries"] == len(layout.transfers) - 1
        assert attrs["objects_moved"] == len(set(moved)) - 1
        assert attrs["into_containers"] == sum(t.container_id is not None for t in layout.transfers)
        assert attrs["same_class"] == int(len({objects[i].class_name for i in moved}) == 1)
        assert attrs["pauses"] == int(all(t.pause for t in layout.transfers))
        for t in layout.transfers:
            assert not objects[t.object_id].is_container
            if t.container_id is None:
                assert REACH_X[0] <= t.target.x <= REACH_X[1] and REACH_Y[0] <= t.target.y <= REACH_Y[1]
            else:
                assert is_inside(t.target, objects[t.container_id])
        for name, value in attrs.items():
            assert 0 <= value < ATTRIBUTES[name]
            seen[name].add(value)
    # every head's every class occurs, so pretraining sees each of them
    assert all(seen[name] == set(range(n)) for name, n in ATTRIBUTES.items()), seen


def test_the_command_writes_shards_that_the_pretraining_reads_as_one_folder(tmp_path):
    for shard in ("0/2", "1/2"):
        argv = ["--cell", str(SMALL_CELL), "--seed", "3", "--quiet", "activity", str(tmp_path)]
        assert _synth([*argv, "--count", "3", "--shard", shard]) == 0
    root = tmp_path / "activity"
    assert sorted(p.name for p in root.glob("manifest*.csv")) == ["manifest_0.csv", "manifest_1.csv"]
    items, heads = scan_activity(root)
    assert heads == ATTRIBUTES and len(items) == 3 and len({it.path for it in items}) == 3
    cap = cv2.VideoCapture(str(items[0].path))
    ok, frame = cap.read()
    assert ok and frame.shape == (320, 320, 3) and cap.get(cv2.CAP_PROP_FRAME_COUNT) >= 20
    assert _synth(["--quiet", "activity", str(tmp_path), "--shard", "2/2"]) == 2
