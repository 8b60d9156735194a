"""`mlmd demo`: one job end to end, and a plain report of a stage that is not available."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from mlmd.config import load_cell_config
from mlmd.demo import run_demo
from tests.support import write_test_config


def test_demo_runs_every_stage_and_prints_each(
    with_testcell: None, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cell = load_cell_config(write_test_config(tmp_path / "cell.yaml"))
    assert run_demo(cell, tmp_path / "state", task=4) == 0
    out = capsys.readouterr().out
    for state in ("AWAIT_DEMO", "CLASSIFY", "DETECT", "PROMPT", "PLAN", "EXECUTE"):
        assert f"\n{state}" in out
    assert "task 4 (follow_motion, classifier, 95%)" in out
    assert "goal reached" in out and out.rstrip().endswith("result: DONE")


def test_demo_says_plainly_which_stage_is_missing(
    with_testcell: None, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path = write_test_config(tmp_path / "cell.yaml")
    data = yaml.safe_load(path.read_text())
    data["stages"]["detector"] = {"use": "not_written_yet"}
    path.write_text(yaml.safe_dump(data))
    assert run_demo(load_cell_config(path), tmp_path / "state", task=1) == 1
    out = capsys.readouterr().out
    assert "DETECT      NOT AVAILABLE in this installation: no detector named 'not_written_yet'" in out
    assert "not reached: PROMPT, PLAN, EXECUTE" in out
    assert "CLASSIFY    ok" in out  # the stages before it ran for real


def test_demo_answers_a_hold_as_the_operator_and_says_so(
    with_testcell: None, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    # 30 %, the template reads it: 95 % together, short of a cell that asks for 99 %
    monkeypatch.setenv("MLMD_TEST_CONFIDENCE", "0.3")
    path = write_test_config(tmp_path / "cell.yaml", confirm_before_execute=True, min_task_confidence=0.99)
    cell = load_cell_config(path)
    assert run_demo(cell, tmp_path / "a", task=2, play_operator=False) == 1
    assert "result: CONFIRM_TASK, held for the operator" in capsys.readouterr().out
    assert run_demo(cell, tmp_path / "b", task=2) == 0
    out = capsys.readouterr().out
    assert "CONFIRM_TASK confirm" in out and "CONFIRM_PLAN confirm" in out
    assert "operator (played by mlmd demo" in out and out.rstrip().endswith("result: DONE")
