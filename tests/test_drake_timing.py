"""Toppra timing of straight joint segments: within limits, and close to time-optimal."""

from __future__ import annotations

import numpy as np
import pytest
from mlmd_plugins.drake.cell import build_robot_diagram
from mlmd_plugins.drake.robot import speed_limits
from mlmd_plugins.drake.scenes import default_cell
from mlmd_plugins.drake.timing import time_polyline, time_segment


@pytest.fixture(scope="module")
def setup():
    cell = default_cell()
    diagram, _ = build_robot_diagram(cell)
    vmax = speed_limits(cell.robot)
    yield diagram.plant(), vmax, 2.0 * vmax
    del diagram  # the diagram owns the plant: it must outlive the tests


def test_a_long_move_reaches_the_bottleneck_speed_and_its_bang_coast_bang_time(setup):
    plant, vmax, amax = setup
    qa, qb = np.zeros(6), np.array([2.0, 0.5, -0.3, 0.2, 0.4, 1.0])
    t, q = time_segment(plant, qa, qb, vmax, amax, 0.01)
    v = np.diff(q, axis=0) / np.diff(t)[:, None]
    assert np.max(np.abs(v[:, 0])) == pytest.approx(vmax[0], rel=0.02)  # joint 1 is the bottleneck
    # trapezoid of joint 1 alone: d / v + v / a
    assert t[-1] == pytest.approx(2.0 / vmax[0] + vmax[0] / amax[0], rel=0.02)
    np.testing.assert_allclose(q[[0, -1]], [qa, qb])


def test_a_polyline_stops_at_its_corners_and_a_null_move_still_has_two_samples(setup):
    plant, vmax, amax = setup
    corner = np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.0])
    second = corner + np.array([0, 0.5, 0, 0, 0, 0])
    t, q = time_polyline(plant, [np.zeros(6), corner, second], vmax, amax, 0.01)
    k = int(np.argmin(np.linalg.norm(q - corner, axis=1)))
    assert np.linalg.norm(q[k] - corner) < 1e-12
    assert np.linalg.norm(q[k + 1] - q[k]) / (t[k + 1] - t[k]) < 0.1 * vmax[1]  # nearly at rest
    t, q = time_polyline(plant, [corner, corner], vmax, amax, 0.01)
    assert len(t) == 2 and np.all(np.diff(t) > 0)
