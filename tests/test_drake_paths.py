"""RRT-Connect and shortcuts, on a joint space with a wall only a detour passes."""

from __future__ import annotations

import itertools

import numpy as np
from mlmd_plugins.drake.paths import connect


def wall_edge(qa, qb, step=0.01):
    """Free unless a point crosses the wall |q0| < 0.1 with q1 < 0.8 (6-D, others free)."""
    n = max(2, int(np.ceil(np.max(np.abs(qb - qa)) / step)) + 1)
    for s in np.linspace(0.0, 1.0, n):
        q = qa + s * (qb - qa)
        if abs(q[0]) < 0.1 and q[1] < 0.8:
            return False
    return True


def test_rrt_connect_finds_a_detour_around_a_wall_and_every_edge_is_valid():
    lower, upper = -np.full(6, 2.0), np.full(6, 2.0)
    qa, qb = np.array([-0.5, 0, 0, 0, 0, 0.0]), np.array([0.5, 0, 0, 0, 0, 0.0])
    assert not wall_edge(qa, qb)
    path = connect(qa, qb, wall_edge, lower, upper, np.random.default_rng(0))
    assert path is not None
    np.testing.assert_allclose(path[0], qa)
    np.testing.assert_allclose(path[-1], qb)
    assert all(wall_edge(a, b) for a, b in itertools.pairwise(path))
    assert max(q[1] for q in path) >= 0.8  # it went over the wall


def test_a_free_straight_line_is_returned_as_is():
    qa, qb = np.zeros(6), np.full(6, 0.3)
    assert len(connect(qa, qb, lambda a, b: True, -np.ones(6), np.ones(6), np.random.default_rng(0))) == 2


def test_no_path_through_a_closed_wall_returns_none():
    closed = lambda a, b: not (min(a[0], b[0]) <= 0.0 <= max(a[0], b[0]))  # noqa: E731
    qa, qb = np.array([-0.5, 0, 0, 0, 0, 0.0]), np.array([0.5, 0, 0, 0, 0, 0.0])
    rng = np.random.default_rng(0)
    assert connect(qa, qb, closed, -np.ones(6), np.ones(6), rng, max_iterations=200) is None
