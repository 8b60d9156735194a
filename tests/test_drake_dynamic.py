"""The "drake_sim" backend's dynamic mode: the part follows the cup by a weld, falls when
let go and rests where gravity and contact put it; stop() stops; recordings are written.

Plans are short (one step, or the first items of one) to keep the simulations brief.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from mlmd_plugins.drake.backend import DrakeSimBackend
from mlmd_plugins.drake.cell import CONTAINER_FLOOR_M
from mlmd_plugins.drake.dynamic import timeline
from mlmd_plugins.drake.robot import home
from mlmd_plugins.drake.scenes import into_containers, make_object, scene_of, tool_pose

from mlmd.components import ComponentContext
from mlmd.config import ConfigError
from mlmd.goals import object_in_target
from mlmd.model import ActionSequence, GripperCommand, PickPlace
from tests.test_drake_backend import backend, cell, planner, two_part_scene  # noqa: F401 (fixtures)


@pytest.fixture(scope="module")
def boxed(cell, planner):  # noqa: F811
    """One pentagon put into a container: the scene, the plan, and both modes' reports
    (the dynamic run also records its replay)."""
    scene = scene_of(
        cell,
        [
            make_object(cell, "white_container", 0.42, 0.14, 0.2),
            make_object(cell, "pentagon", 0.36, -0.12, 0.7),
        ],
    )
    plan = planner.plan(into_containers(scene), scene)
    return scene, plan


@pytest.fixture(scope="module")
def boxed_runs(cell, boxed, tmp_path_factory):  # noqa: F811
    scene, plan = boxed
    where = tmp_path_factory.mktemp("dynamic")
    kinematic = backend(cell, where).execute(plan, scene)
    recorder = backend(cell, where, mode="dynamic", record_html="record/dynamic.html")
    dynamic = recorder.execute(plan, scene)
    recorder.deactivate()
    return kinematic, dynamic, where


def test_a_part_put_in_a_container_ends_inside_it_where_playback_puts_it(boxed, boxed_runs):
    scene, plan = boxed
    kinematic, dynamic, _ = boxed_runs
    assert dynamic.completed and dynamic.items_executed == dynamic.items_total == len(plan.items)
    box, part = dynamic.final_poses[0], dynamic.final_poses[1]
    np.testing.assert_allclose(box.position, scene.objects[0].position)  # fixed
    assert object_in_target("pentagon", part, "white_container", box)
    # resting on the container's floor, within a few mm (here: a fraction) of the playback
    assert part.position[2] == pytest.approx(CONTAINER_FLOOR_M + scene.objects[1].height, abs=5e-4)
    assert np.linalg.norm(np.subtract(part.position, kinematic.final_poses[1].position)) < 2e-3
    assert part.yaw() == pytest.approx(kinematic.final_poses[1].yaw(), abs=0.01)
    assert abs(part.rotation()[2, 2] - 1.0) < 1e-4  # lying flat
    # one put-down, reported where the part came to rest
    ((index, rest),) = dynamic.releases
    assert index == 1 and np.allclose(rest.position, part.position, atol=1e-4)
    assert "found no part" not in dynamic.detail and "dynamic:" in dynamic.detail


def test_the_dynamic_run_is_recorded_as_a_static_replay(boxed_runs):
    _, dynamic, where = boxed_runs
    assert dynamic.artifacts == (where / "record" / "dynamic.html",)
    html = dynamic.artifacts[0].read_text()
    assert "<title>Drake MeshCat" in html and "handle_command_bytearray" in html


def test_a_part_let_go_above_the_table_falls_and_rests_on_it(cell, planner, tmp_path):  # noqa: F811
    scene = scene_of(cell, [make_object(cell, "square", 0.40, -0.10, 0.0)])
    height = scene.objects[0].height
    drop = 0.03  # released with its bottom 3 cm above the table, turned by 90 degrees
    pick = tool_pose(np.array([0.40, -0.10, height]))
    place = tool_pose(np.array([0.40, 0.10, height + drop]), np.pi / 2)
    plan = planner.plan(ActionSequence(1, (PickPlace(0, "square", pick, place, "table"),), "t"), scene)
    report = backend(cell, tmp_path, mode="dynamic").execute(plan, scene)
    assert report.completed
    final = report.final_poses[0]
    assert final.position[2] == pytest.approx(cell.table.height + height, abs=5e-4)
    assert np.linalg.norm(np.subtract(final.position[:2], [0.40, 0.10])) < 3e-3
    # landing turns it a little, by how it meets the table: 0.015-0.044 rad measured over
    # 2-3 cm falls, the arm put there by the closed-form IK or by SNOPT (a sub-millimetre
    # difference in the release; session 20)
    assert final.yaw() == pytest.approx(np.pi / 2, abs=0.05)
    assert abs(final.rotation()[2, 2] - 1.0) < 1e-4


def test_a_cup_that_closes_over_nothing_holds_nothing(cell, planner, tmp_path):  # noqa: F811
    scene = scene_of(cell, [make_object(cell, "round", 0.40, -0.10, 0.0)])
    miss = tool_pose(np.array([0.44, -0.10, 0.025]))  # 4 cm beside the part
    place = tool_pose(np.array([0.40, 0.10, 0.027]))
    full = planner.plan(ActionSequence(1, (PickPlace(0, "round", miss, place, "t"),), "x"), scene)
    # up to the lift after the close: enough to see whether anything came along
    close = next(k for k, item in enumerate(full.items) if isinstance(item, GripperCommand))
    plan = dataclasses.replace(full, items=full.items[: close + 2])
    report = backend(cell, tmp_path, mode="dynamic").execute(plan, scene)
    assert report.completed and report.items_executed == close + 2
    assert "step 0: the suction cup found no part" in report.detail
    np.testing.assert_allclose(report.final_poses[0].position, scene.objects[0].position, atol=2e-4)
    assert report.releases == ()


def test_the_timeline_runs_the_moves_back_to_back(cell, boxed):  # noqa: F811
    _, plan = boxed
    layout = timeline(plan, home(cell.robot))
    assert layout.trajectory.end_time() == pytest.approx(plan.duration)
    assert layout.ends[-1] == pytest.approx(plan.duration)
    assert list(layout.ends) == sorted(layout.ends)
    # a gripper command happens where the move before it ended, with the arm there
    for k, item in enumerate(plan.items):
        if isinstance(item, GripperCommand):
            q_end = plan.items[k - 1].trajectory.positions[-1]
            np.testing.assert_allclose(layout.trajectory.value(layout.ends[k])[:, 0], q_end, atol=1e-9)


def test_an_unknown_mode_names_the_key_and_the_modes(cell, tmp_path):  # noqa: F811
    with pytest.raises(ConfigError, match=r"stages\.backend\.settings\.mode.*kinematic, dynamic.*'fast'"):
        DrakeSimBackend(ComponentContext(cell, {"mode": "fast"}, tmp_path, "drake_sim"))


def test_a_diverging_contact_solver_fails_the_step_with_where_and_why(
    cell,  # noqa: F811
    planner,  # noqa: F811
    two_part_scene,  # noqa: F811
    tmp_path,
    monkeypatch,
):
    from mlmd_plugins.drake import dynamic

    from mlmd.components import StageError

    plan = planner.plan(into_containers(two_part_scene), two_part_scene)
    real = dynamic.DynamicCell.advance_to_step

    def diverge_late(self, n):
        if n * dynamic.TIME_STEP_S > 1.0:
            raise RuntimeError("The SAP solver failed to converge at simulation time = 1.0.\nReasons: ...")
        real(self, n)

    monkeypatch.setattr(dynamic.DynamicCell, "advance_to_step", diverge_late)
    with pytest.raises(
        StageError,
        match=r"solver failed at t = 0\.9\d\d s, during plan item 1 of \d+: The SAP solver failed[^\n]*$",
    ):
        backend(cell, tmp_path, mode="dynamic").execute(plan, two_part_scene)
