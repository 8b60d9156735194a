"""Time parameterisation of joint-space polylines with Drake's Toppra.

Each straight segment of a path is timed on its own, from rest to rest, within the
axis speeds and accelerations: the robot stops at every corner, so it moves exactly on
the segments the collision checker verified. Toppra bounds the speeds at its grid
points; the result is measured at every sample and stretched in time if any joint
would still exceed a limit, so the limits hold on every sample, not only on the grid.
"""

from __future__ import annotations

import itertools

import numpy as np
from pydrake.multibody.optimization import Toppra
from pydrake.multibody.plant import MultibodyPlant
from pydrake.trajectories import PiecewisePolynomial

GRID_POINTS = 12


def time_segment(
    plant: MultibodyPlant,
    qa: np.ndarray,
    qb: np.ndarray,
    vmax: np.ndarray,
    amax: np.ndarray,
    dt: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Sample times (from 0) and positions (N, dof) of a rest-to-rest move from qa to qb."""
    delta = qb - qa
    if np.max(np.abs(delta)) < 1e-9:
        return np.array([0.0]), qa[None, :].copy()
    path = PiecewisePolynomial.FirstOrderHold([0.0, 1.0], np.stack([qa, qb], axis=1))
    toppra = Toppra(path, plant, np.linspace(0.0, 1.0, GRID_POINTS))
    toppra.AddJointVelocityLimit(-vmax, vmax)
    toppra.AddJointAccelerationLimit(-amax, amax)
    s = toppra.SolvePathParameterization()
    if s is None:
        raise RuntimeError("Toppra found no parameterisation within the limits")
    duration = s.end_time() - s.start_time()
    n = max(2, int(np.ceil(duration / dt)) + 1)
    t = np.linspace(s.start_time(), s.end_time(), n)
    sv = s.vector_values(t)[0]
    sd = s.MakeDerivative(1).vector_values(t)[0]
    sdd = s.MakeDerivative(2).vector_values(t)[0]
    # Stretch time by the worst excess over the limits (speed scales 1/k, accel 1/k^2).
    k = max(
        1.0,
        float(np.max(np.abs(np.outer(sd, delta)) / vmax)),
        float(np.sqrt(np.max(np.abs(np.outer(sdd, delta)) / amax))),
    )
    sv = np.clip(sv, 0.0, 1.0)
    sv[0], sv[-1] = 0.0, 1.0
    return (t - t[0]) * k, qa + np.outer(sv, delta)


def time_polyline(
    plant: MultibodyPlant,
    waypoints: list[np.ndarray],
    vmax: np.ndarray,
    amax: np.ndarray,
    dt: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Times and positions through every waypoint, stopping at each."""
    times, positions = [np.array([0.0])], [waypoints[0][None, :]]
    t_end = 0.0
    for qa, qb in itertools.pairwise(waypoints):
        t, q = time_segment(plant, qa, qb, vmax, amax, dt)
        if len(t) > 1:
            times.append(t[1:] + t_end)
            positions.append(q[1:])
            t_end += t[-1]
    if t_end == 0.0:  # nothing to move: hold still for one sample (a move has two at least)
        return np.array([0.0, dt]), np.repeat(waypoints[0][None, :], 2, axis=0)
    return np.concatenate(times), np.concatenate(positions)
