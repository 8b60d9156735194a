"""The grounded predictor's steps through the Drake planner, the safety gate and the
simulated cell, judged by the task template's own goal and by the synthetic truth."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from mlmd.components import ComponentContext
from mlmd.safety import check_plan
from tests.test_predict_tasks import CELL, grounded, judge, make_case


@pytest.fixture(scope="module")
def cell_parts():
    from mlmd_plugins.drake.backend import DrakeSimBackend
    from mlmd_plugins.drake.planner import DrakePlanner

    planner = DrakePlanner(ComponentContext(CELL, {}, Path("/tmp/unused"), "drake"))
    planner.configure()
    backend = DrakeSimBackend(ComponentContext(CELL, {}, Path("/tmp/unused"), "drake_sim"))
    return planner, backend


@pytest.mark.parametrize(("task", "seed"), [(1, 1), (5, 2), (6, 3), (2, 0)])
def test_planned_and_simulated_the_goal_is_reached(cell_parts, task: int, seed: int) -> None:
    from mlmd_plugins.tasks.templates import ALL_TASKS

    planner, backend = cell_parts
    case = make_case(task, seed, True)
    actions = grounded().predict(case.prompt, case.scene, case.observed)
    plan = planner.plan(actions, case.scene)
    assert check_plan(plan, CELL) == []
    report = backend.execute(plan, case.scene)
    assert report.completed, report.detail
    assert "found no part" not in report.detail
    template = next(t for t in ALL_TASKS if t.task == task)()
    assert template.goal_reached(case.prompt, case.scene, report)
    # where the simulation put each part agrees with the kinematic playback the truth judges
    assert judge(case, actions.steps)
    for step in actions.steps[-1:]:
        final = report.final_poses[step.object_index].position
        assert math.dist(final[:2], step.place.position[:2]) < 0.003


@pytest.mark.parametrize(("mode", "seed"), [("kinematic", 4), ("dynamic", 2)])
def test_a_stack_is_planned_clear_and_stands_where_it_was_put(cell_parts, mode: str, seed: int) -> None:
    from mlmd_plugins.drake.backend import DrakeSimBackend

    from mlmd.shapes import shape_of

    planner, _ = cell_parts
    backend = DrakeSimBackend(ComponentContext(CELL, {"mode": mode}, Path("/tmp/unused"), "drake_sim"))
    case = make_case(5, seed, True)
    actions = grounded().predict(case.prompt, case.scene, case.observed)
    box = next(o for o in case.scene.objects if o.class_name in actions.steps[0].target)
    plan = planner.plan(actions, case.scene)
    assert check_plan(plan, CELL) == []
    report = backend.execute(plan, case.scene)
    assert report.completed, report.detail
    # each part rests on the one before it, its centre on the container's
    top = box.position[2] + shape_of(box.class_name).floor
    for step in actions.steps:
        final = report.final_poses[step.object_index].position
        top += case.scene.objects[step.object_index].height
        assert math.dist(final[:2], box.position[:2]) < 0.001
        assert final[2] == pytest.approx(top, abs=0.0005)
