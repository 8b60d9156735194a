"""``mlmd bench keyframes``: scoring demo key frames against the synthetic truth."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest
from mlmd_plugins.detectors import keyframe_bench as kb

from tests.test_predict_tasks import CELL


def _xy(x: float, y: float) -> np.ndarray:
    return np.array([x, y])


def test_a_true_object_takes_a_detection_of_its_class_near_it() -> None:
    truth = [("flower", _xy(0.40, 0.00)), ("round", _xy(0.30, 0.10)), ("square", _xy(0.50, -0.10))]
    found = [
        ("flower", _xy(0.41, 0.005)),  # 11 mm off: found
        ("hexagon", _xy(0.30, 0.11)),  # near the round, another class: wrong
        ("square", _xy(0.55, -0.10)),  # 50 mm off: the square is missed, this is extra
    ]
    missed, wrong, extra = kb.score(found, truth)
    assert missed == ("square",)
    assert wrong == (("round", "hexagon"),)
    assert extra == ("square",)


def test_a_detection_of_the_right_class_is_preferred_over_a_nearer_one() -> None:
    truth = [("flower", _xy(0.40, 0.00))]
    found = [("hexagon", _xy(0.401, 0.0)), ("flower", _xy(0.41, 0.0))]
    assert kb.score(found, truth) == ((), (), ("hexagon",))


def _frame(hand: bool, kind: str, missed=(), lighting="bright") -> kb.FrameResult:
    return kb.FrameResult("j", lighting, kind, 0, hand, 3, tuple(missed), (), (), 0.01)


def test_frames_with_the_hand_in_view_are_counted_apart() -> None:
    summary = kb.summarise(
        [
            _frame(False, "start"),
            _frame(True, "pause", ["flower"]),
            _frame(False, "pause", ["round", "square"]),
        ]
    )
    assert summary["bright/hand"]["missed"] == 1 and summary["bright/hand"]["frames_right"] == 0
    assert summary["bright/pause"] == {
        "frames": 1, "frames_right": 0, "objects": 3, "missed": 2, "wrong_class": 0, "extra": 0,
        "found_pct": pytest.approx(33.33), "median_ms": 10.0,
    }  # fmt: skip
    assert summary["bright/start"]["frames_right"] == 1


@pytest.fixture(scope="module")
def jobs(tmp_path_factory) -> Path:
    from mlmd_plugins.synthetic.job import write_job_folder

    root = tmp_path_factory.mktemp("kf") / "jobs"
    write_job_folder(root / "bright" / "task1" / "seed0000", 1, 0, "bright", CELL)
    return root


def test_the_command_scores_every_key_frame_of_a_rendered_demo(jobs: Path, tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    kb.setup(parser)
    out = tmp_path / "kf.json"
    assert kb.run(parser.parse_args([str(jobs), "--json", str(out)])) == 0
    report = json.loads(out.read_text())
    frames = report["frames"]
    assert frames[0]["kind"] == "start" and frames[-1]["kind"] == "end"
    truth = json.loads((jobs / "bright" / "task1" / "seed0000" / "ground_truth.json").read_text())
    assert all(f["objects"] == len(truth["object_ids"]) for f in frames)
    # a bright task-1 demo's first and last frames, without the hand, read right
    assert report["summary"]["bright/start"]["frames_right"] == 1
    assert report["summary"]["bright/end"]["frames_right"] == 1


def test_a_folder_without_jobs_is_refused(tmp_path: Path, capsys) -> None:
    parser = argparse.ArgumentParser()
    kb.setup(parser)
    assert kb.run(parser.parse_args([str(tmp_path)])) == 2
    assert "no job folders" in capsys.readouterr().out
