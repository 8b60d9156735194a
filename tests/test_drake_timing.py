"""Timing of straight joint segments: within the limits at every sample, and time-optimal."""

from __future__ import annotations

import numpy as np
import pytest
from mlmd_plugins.drake.robot import speed_limits
from mlmd_plugins.drake.scenes import default_cell
from mlmd_plugins.drake.timing import time_polyline, time_segment


@pytest.fixture(scope="module")
def limits():
    vmax = speed_limits(default_cell().robot)
    return vmax, 2.0 * vmax


def _within_limits(t, q, vmax, amax) -> None:
    dt = np.diff(t)
    v = np.diff(q, axis=0) / dt[:, None]
    assert np.all(np.abs(v) <= vmax * (1 + 1e-9))
    a = np.diff(v, axis=0) / dt[1:, None]
    assert np.all(np.abs(a) <= amax * (1 + 1e-6))


def test_a_long_move_reaches_the_bottleneck_speed_and_its_bang_coast_bang_time(limits):
    vmax, amax = limits
    qa, qb = np.zeros(6), np.array([2.0, 0.5, -0.3, 0.2, 0.4, 1.0])
    t, q = time_segment(qa, qb, vmax, amax, 0.01)
    v = np.diff(q, axis=0) / np.diff(t)[:, None]
    assert np.max(np.abs(v[:, 0])) == pytest.approx(vmax[0], rel=0.01)  # joint 1 is the bottleneck
    # trapezoid of joint 1 alone: d / v + v / a
    assert t[-1] == pytest.approx(2.0 / vmax[0] + vmax[0] / amax[0], rel=1e-9)
    np.testing.assert_allclose(q[[0, -1]], [qa, qb])
    assert np.all(np.diff(t) <= 0.01 + 1e-12)
    _within_limits(t, q, vmax, amax)
    # on the line from qa to qb, never back: the path the collision checker verified
    s = q @ (qb - qa) / np.dot(qb - qa, qb - qa)
    np.testing.assert_allclose(q, np.outer(s, qb - qa), atol=1e-12)
    assert np.all(np.diff(s) >= 0)


def test_a_short_move_is_a_triangle_below_the_speed_limit(limits):
    vmax, amax = limits
    d = 0.2 * vmax[3] ** 2 / amax[3]  # too short for joint 4 to reach its speed
    qb = np.zeros(6)
    qb[3] = d
    t, q = time_segment(np.zeros(6), qb, vmax, amax, 0.002)
    assert t[-1] == pytest.approx(2 * np.sqrt(d / amax[3]), rel=1e-9)  # accelerate half, brake half
    v = np.diff(q[:, 3]) / np.diff(t)
    assert np.max(v) < vmax[3] and np.max(v) == pytest.approx(np.sqrt(d * amax[3]), rel=0.02)
    _within_limits(t, q, vmax, amax)


def test_a_polyline_stops_at_its_corners_and_a_null_move_still_has_two_samples(limits):
    vmax, amax = limits
    corner = np.array([0.5, 0.0, 0.0, 0.0, 0.0, 0.0])
    second = corner + np.array([0, 0.5, 0, 0, 0, 0])
    t, q = time_polyline([np.zeros(6), corner, second], vmax, amax, 0.01)
    k = int(np.argmin(np.linalg.norm(q - corner, axis=1)))
    assert np.linalg.norm(q[k] - corner) < 1e-12
    assert np.linalg.norm(q[k + 1] - q[k]) / (t[k + 1] - t[k]) < 0.1 * vmax[1]  # nearly at rest
    _within_limits(t, q, vmax, amax)
    t, q = time_polyline([corner, corner], vmax, amax, 0.01)
    assert len(t) == 2 and np.all(np.diff(t) > 0)
