"""The job store: stage outputs saved atomically, the latest job's kept in memory."""

from __future__ import annotations

from pathlib import Path

import pytest

from mlmd.jobfiles import JobStore


def test_a_stage_saved_is_loaded_from_memory_for_the_latest_job_and_from_disk_after(tmp_path: Path) -> None:
    store = JobStore(tmp_path / "jobs")
    scene = {"objects": [1, 2, 3]}
    store.save_stage("j1", "DETECT", scene)
    assert store.load_stage("j1", "DETECT") is scene  # no second read of the file
    # a restarted process (a new store) reads what was written
    again = JobStore(tmp_path / "jobs").load_stage("j1", "DETECT")
    assert again == scene and again is not scene
    # saving for another job forgets the first job's outputs: they come from disk
    store.save_stage("j2", "DETECT", {"objects": []})
    first = store.load_stage("j1", "DETECT")
    assert first == scene and first is not scene
    # a stage saved again is what is loaded
    store.save_stage("j2", "DETECT", {"objects": [9]})
    assert store.load_stage("j2", "DETECT") == {"objects": [9]}
    assert JobStore(tmp_path / "jobs").load_stage("j2", "DETECT") == {"objects": [9]}
    with pytest.raises(KeyError, match="no saved output of PLAN"):
        store.load_stage("j2", "PLAN")
