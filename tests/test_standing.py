"""What each detected object stands on: a part measured in a container (eq. (2) counts
the floor) is rebuilt from the floor up, not through it."""

from __future__ import annotations

import dataclasses
import threading

import numpy as np
import pytest
from mlmd_plugins.drake import dynamic
from mlmd_plugins.drake.scenes import default_cell, make_object, scene_of

from mlmd.model import Plan
from mlmd.shapes import shape_of
from mlmd.standing import standing_heights, support_under, surface_under

FLOOR = shape_of("white_container").floor


@pytest.fixture(scope="module")
def cell():
    return default_cell()


def _in_container(cell, measured_extra: float = FLOOR):
    """A white container with a pentagon lying in it, reported as the depth path does:
    its height measured from the table, so the floor counts."""
    box = make_object(cell, "white_container", 0.40, 0.10, 0.3)
    part = make_object(cell, "pentagon", 0.40, 0.10, 0.0)
    h = shape_of("pentagon").height + measured_extra
    part = dataclasses.replace(part, position=(*part.position[:2], cell.table.height + h), height=h)
    return scene_of(cell, [box, part, make_object(cell, "square", 0.30, -0.15, 0.0)])


def test_a_part_in_a_container_stands_on_its_floor(cell) -> None:
    scene = _in_container(cell)
    box_h, part_h, loose_h = standing_heights(scene, cell.table.height)
    assert box_h == shape_of("white_container").height
    assert part_h == pytest.approx(shape_of("pentagon").height)  # the floor taken off
    assert loose_h == pytest.approx(shape_of("square").height)  # on the table: as measured
    table = cell.table.height
    assert surface_under(0.40, 0.10, scene.objects, table) == pytest.approx(table + FLOOR)
    assert surface_under(0.30, -0.15, scene.objects, table) == table


def test_a_part_let_go_over_another_rests_on_its_top(cell) -> None:
    scene = _in_container(cell)
    table, part = cell.table.height, scene.objects[1]
    # over the pentagon: its top face, not the floor under it
    assert support_under(0.40, 0.10, scene.objects, table) == pytest.approx(part.position[2])
    # beside it, still in the container: the floor; outside: the table
    assert support_under(0.40 + 0.03, 0.10, scene.objects, table) == pytest.approx(table + FLOOR)
    assert support_under(0.30, 0.25, scene.objects, table) == table
    # surface_under knows only floors and the table
    assert surface_under(0.40, 0.10, scene.objects, table) == pytest.approx(table + FLOOR)


def test_a_misread_top_keeps_the_measured_height(cell) -> None:
    # a top that would leave the part less than half its measured height is a misreading
    scene = _in_container(cell, measured_extra=-0.8 * shape_of("pentagon").height)
    measured = scene.objects[1].height
    assert standing_heights(scene, cell.table.height)[1] == pytest.approx(measured)


def test_the_dynamic_simulation_leaves_a_part_in_a_container_where_it_lies(cell) -> None:
    # rebuilt through the floor, the part was flung metres away at the first step
    scene = _in_container(cell)
    run = dynamic.simulate(cell, Plan((), (), "none"), scene, None, threading.Event())
    before, after = np.array(scene.objects[1].position), np.array(run.final_poses[1].position)
    assert np.linalg.norm(after - before) < 1e-3
