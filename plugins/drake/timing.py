"""Time parameterisation of joint-space polylines.

Each straight segment of a path is timed on its own, from rest to rest, within the
axis speeds and accelerations: the robot stops at every corner, so it moves exactly on
the segments the collision checker verified. On a straight joint-space segment
``q(s) = qa + s (qb - qa)`` the joint limits bound the path speed and acceleration by
the tightest joint alone (``|s'| <= min_j vmax_j / |d_j|``, likewise ``s''``), so the
time-optimal profile is that joint's trapezoid (a triangle when the move is too short
to reach the speed), in closed form: every sample is within the limits exactly, where
Drake's Toppra (used until session 8) bounded them only at its grid points, needed a
stretch afterwards, and took 1.6 ms a move against 0.05.
"""

from __future__ import annotations

import itertools
import math

import numpy as np


def time_segment(
    qa: np.ndarray, qb: np.ndarray, vmax: np.ndarray, amax: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Sample times (from 0) and positions (N, dof) of a rest-to-rest move from qa to qb:
    the time-optimal trapezoid within the joint speeds ``vmax`` and accelerations ``amax``."""
    delta = qb - qa
    span = np.abs(delta)
    if np.max(span) < 1e-9:
        return np.array([0.0]), qa[None, :].copy()
    moving = span > 0
    speed = float(np.min(vmax[moving] / span[moving]))  # path speed limit, in s per second
    accel = float(np.min(amax[moving] / span[moving]))
    ramp = min(speed / accel, math.sqrt(1.0 / accel))  # a triangle when the speed is not reached
    peak = accel * ramp
    cruise = (1.0 - accel * ramp * ramp) / peak
    duration = 2.0 * ramp + cruise
    t = np.linspace(0.0, duration, max(2, math.ceil(duration / dt) + 1))
    s = np.where(
        t < ramp,
        0.5 * accel * t * t,
        np.where(
            t <= ramp + cruise,
            0.5 * accel * ramp * ramp + peak * (t - ramp),
            1.0 - 0.5 * accel * np.square(duration - t),
        ),
    )
    s = np.clip(s, 0.0, 1.0)
    s[0], s[-1] = 0.0, 1.0
    return t, qa + np.outer(s, delta)


def time_polyline(
    waypoints: list[np.ndarray],
    vmax: np.ndarray,
    amax: np.ndarray,
    dt: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Times and positions through every waypoint, stopping at each."""
    times, positions = [np.array([0.0])], [waypoints[0][None, :]]
    t_end = 0.0
    for qa, qb in itertools.pairwise(waypoints):
        t, q = time_segment(qa, qb, vmax, amax, dt)
        if len(t) > 1:
            times.append(t[1:] + t_end)
            positions.append(q[1:])
            t_end += t[-1]
    if t_end == 0.0:  # nothing to move: hold still for one sample (a move has two at least)
        return np.array([0.0, dt]), np.repeat(waypoints[0][None, :], 2, axis=0)
    return np.concatenate(times), np.concatenate(positions)
