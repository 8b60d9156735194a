"""The worked example: a seventh task from a third-party package, through the entry point."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mlmd.model import (
    Category,
    Demo,
    DetectedObject,
    DetectedScene,
    ExecutionReport,
    JobRequest,
    KeyFrame,
    KeyFrameKind,
    ObservedDemo,
    Pose,
    SceneCapture,
)
from mlmd.plugins import Plugins
from mlmd.prompting import check_prompt, token_text
from tests.support import REPO, install_entry_point

EXAMPLE = REPO / "examples" / "mlmd-take-out"


@pytest.fixture
def take_out(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    install_entry_point(tmp_path, "mlmd-take-out", {"take_out": "mlmd_take_out"})
    monkeypatch.syspath_prepend(str(EXAMPLE))
    monkeypatch.syspath_prepend(str(tmp_path))


def _obj(cls: str, x: float, y: float) -> DetectedObject:
    category = Category.BASE if cls.endswith("container") else Category.DRAGGED
    crop = np.full((20, 20, 3), 90 if category == Category.BASE else 200, np.uint8)
    return DetectedObject(
        cls, category, 0.9, (0, 0, 20, 20), (10, 10), (x, y, 0.025), 0.025, (0.03, 0.03), 0.0, crop
    )


def _frame(kind: KeyFrameKind, *objects: DetectedObject) -> KeyFrame:
    return KeyFrame(0, 0.0, kind, np.zeros((8, 8, 3), np.uint8), objects)


def _scene(*objects: DetectedObject) -> DetectedScene:
    capture = SceneCapture(np.zeros((8, 8, 3), np.uint8), np.zeros((8, 8), np.uint16), None, Pose((0, 0, 0)))
    return DetectedScene(capture, objects)


def test_the_example_package_registers_task_seven(take_out: None) -> None:
    plugins = Plugins()
    assert "take_out" in plugins.plugin_names()
    templates = plugins.task_templates()
    assert sorted(templates) == [1, 2, 3, 4, 5, 6, 7]
    assert templates[7].video_type == "take_out"


def test_task_seven_fills_its_prompt_and_judges_its_goal(take_out: None) -> None:
    template = Plugins().task_templates()[7]
    box = _obj("white_container", 0.45, 0.10)
    demo = ObservedDemo(
        Demo(Path("demo.mp4"), 30.0, 90, 8, 8),
        (_frame(KeyFrameKind.START, box, _obj("round", 0.45, 0.10)),
         _frame(KeyFrameKind.END, box, _obj("round", 0.35, -0.05))),
    )  # fmt: skip
    scene = _scene(_obj("square", 0.30, 0.0), box, _obj("round", 0.46, 0.09))
    prompt = template.fill(demo, scene, JobRequest("j", Path(".")))
    assert check_prompt(prompt) == []
    assert token_text(prompt) == "Take the {dragged object} out of the {base object}."
    assert [s.object_index for s in prompt.segments if s.object is not None] == [2, 1]
    out = ExecutionReport("sim", True, 4, 4, {2: Pose((0.30, -0.15, 0.025))})
    still_in = ExecutionReport("sim", True, 4, 4, {2: Pose((0.45, 0.10, 0.028))})
    assert template.goal_reached(prompt, scene, out) is True
    assert template.goal_reached(prompt, scene, still_in) is False


def test_a_job_on_the_daemon_runner_uses_the_plugins_template(
    take_out: None, with_testcell: None, tmp_path: Path
) -> None:
    from tests.test_runner import make_runner, new_job

    runner = make_runner(tmp_path)
    assert 7 in runner.plugins.task_templates()
    job = new_job(runner, request={"task": 7})
    runner.run_to_rest(job)
    record = runner.journal.get(job)
    # The test cell's scene has nothing in a container: task 7's own template explains why.
    assert record.state.value == "FAILED"
    assert record.reason == "take out: the demo should take one object out of a container, it took 0"
