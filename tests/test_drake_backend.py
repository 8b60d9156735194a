"""The "drake_sim" backend: parts follow the cup, drop where released, stop() stops."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
from mlmd_plugins.drake.backend import DrakeSimBackend
from mlmd_plugins.drake.cell import CONTAINER_FLOOR_M
from mlmd_plugins.drake.planner import DrakePlanner
from mlmd_plugins.drake.scenes import default_cell, into_containers, make_object, scene_of, tool_pose

from mlmd.components import ComponentContext, RobotBackend
from mlmd.goals import eid, object_in_target
from mlmd.model import ActionSequence, PickPlace


@pytest.fixture(scope="module")
def cell():
    return default_cell()


@pytest.fixture(scope="module")
def planner(cell):
    p = DrakePlanner(ComponentContext(cell, {}, Path("/tmp/unused"), "drake"))
    p.configure()
    return p


def backend(cell, tmp_path, **settings):
    b = DrakeSimBackend(ComponentContext(cell, settings, tmp_path, "drake_sim"))
    b.configure()
    b.activate()
    return b


@pytest.fixture(scope="module")
def two_part_scene(cell):
    return scene_of(
        cell,
        [
            make_object(cell, "white_container", 0.42, 0.14, 0.2),
            make_object(cell, "pentagon", 0.36, -0.12, 0.7),
            make_object(cell, "letter_e", 0.47, -0.05, -0.4),
        ],
    )


def test_parts_end_in_the_container_they_were_put_in(cell, planner, two_part_scene, tmp_path):
    actions = into_containers(two_part_scene)
    plan = planner.plan(actions, two_part_scene)
    b = backend(cell, tmp_path)
    assert isinstance(b, RobotBackend)
    report = b.execute(plan, two_part_scene)
    assert report.completed and report.items_executed == report.items_total == len(plan.items)
    box = report.final_poses[0]
    np.testing.assert_allclose(box.position, two_part_scene.objects[0].position)  # untouched
    for i in (1, 2):
        part = two_part_scene.objects[i]
        final = report.final_poses[i]
        assert object_in_target(part.class_name, final, "white_container", box)
        # resting on the floor: the top face one part height above it
        assert final.position[2] == pytest.approx(CONTAINER_FLOOR_M + part.height)
    # the parts went to the container's quadrants, as the steps asked: EID within them
    assert eid([(report.final_poses[i].position, box.position) for i in (1, 2)]) < 0.03


def test_a_part_keeps_its_offset_and_turns_with_the_cup(cell, planner, tmp_path):
    scene = scene_of(cell, [make_object(cell, "square", 0.40, -0.10, 0.0)])
    # grasp 5 mm off centre, put down 0.2 m further in y, turned by 90 degrees
    pick = tool_pose(np.array([0.405, -0.10, 0.025]), 0.0)
    place = tool_pose(np.array([0.405, 0.10, 0.027]), np.pi / 2)
    plan = planner.plan(ActionSequence(1, (PickPlace(0, "square", pick, place, "table"),), "test"), scene)
    report = backend(cell, tmp_path).execute(plan, scene)
    final = report.final_poses[0]
    # the centre sat 5 mm behind the cup along -x; turned +90 deg it sits 5 mm along -y
    np.testing.assert_allclose(final.position, [0.405, 0.095, 0.025], atol=1e-4)
    assert final.yaw() == pytest.approx(np.pi / 2, abs=1e-3)


def test_a_cup_that_misses_moves_nothing(cell, planner, tmp_path):
    scene = scene_of(cell, [make_object(cell, "round", 0.40, -0.10, 0.0)])
    miss = tool_pose(np.array([0.44, -0.10, 0.025]))  # 4 cm beside the part
    plan = planner.plan(
        ActionSequence(1, (PickPlace(0, "round", miss, tool_pose(np.array([0.4, 0.1, 0.027])), "t"),), "x"),
        scene,
    )
    report = backend(cell, tmp_path).execute(plan, scene)
    assert report.completed
    np.testing.assert_allclose(report.final_poses[0].position, scene.objects[0].position)
    assert "found no part" in report.detail


# playback in real time takes as long as the plan; the dynamic simulation flat out takes
# seconds too: stopped, each ends within a sample or a 20 ms chunk of the stop
@pytest.mark.parametrize(
    "settings", [{"realtime_factor": 1.0}, {"mode": "dynamic"}], ids=["playback", "dynamic"]
)
def test_stop_from_another_thread_ends_the_run_at_once(cell, planner, two_part_scene, tmp_path, settings):
    plan = planner.plan(into_containers(two_part_scene), two_part_scene)
    assert plan.duration > 2.0
    b = backend(cell, tmp_path, **settings)
    threading.Timer(0.3, b.stop).start()
    t0 = time.monotonic()
    report = b.execute(plan, two_part_scene)
    elapsed = time.monotonic() - t0
    assert not report.completed and report.items_executed < report.items_total
    assert elapsed < 0.6
    assert report.detail.startswith("stopped")
    assert set(report.final_poses) == {0, 1, 2}


def test_bad_settings_name_the_key(cell, tmp_path):
    from mlmd.config import ConfigError

    with pytest.raises(ConfigError, match=r"stages\.backend\.settings\.realtime_factor"):
        DrakeSimBackend(ComponentContext(cell, {"realtime_factor": -1}, tmp_path, "drake_sim"))


def test_record_html_saves_a_static_replay(cell, planner, tmp_path):
    scene = scene_of(
        cell,
        [make_object(cell, "black_container", 0.42, 0.14, 0.0), make_object(cell, "round", 0.36, -0.1, 0)],
    )
    plan = planner.plan(into_containers(scene), scene)
    b = backend(cell, tmp_path, record_html="record/run.html")
    report = b.execute(plan, scene)
    assert report.completed
    assert report.artifacts == (tmp_path / "record" / "run.html",)
    html = report.artifacts[0].read_text()
    assert "<title>Drake MeshCat" in html and "handle_command_bytearray" in html
    b.deactivate()
