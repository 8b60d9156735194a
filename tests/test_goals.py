"""The success predicate (every vertex and edge inside) and EID, on hand-made cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mlmd.goals import eid, object_in_target, point_in_polygon, polygon_inside, target_region
from mlmd.model import Pose

SQUARE_10 = np.array([[-0.05, -0.05], [0.05, -0.05], [0.05, 0.05], [-0.05, 0.05]])
# a U shape: a notch from the top down to y = 0 between x = -0.02 and 0.02
U_SHAPE = np.array(
    [
        [-0.05, -0.05],
        [0.05, -0.05],
        [0.05, 0.05],
        [0.02, 0.05],
        [0.02, 0.0],
        [-0.02, 0.0],
        [-0.02, 0.05],
        [-0.05, 0.05],
    ]
)


def at(x, y, yaw=0.0):
    return Pose.from_xyz_rpy((x, y, 0.0), (0.0, 0.0, yaw))


def test_point_in_polygon_inside_outside_and_on_the_boundary():
    assert point_in_polygon((0.0, 0.0), SQUARE_10)
    assert not point_in_polygon((0.06, 0.0), SQUARE_10)
    assert point_in_polygon((0.05, 0.01), SQUARE_10)  # on an edge counts as inside
    assert not point_in_polygon((0.0, 0.03), U_SHAPE)  # in the notch
    assert point_in_polygon((0.035, 0.03), U_SHAPE)


def test_an_edge_through_a_notch_fails_even_with_every_vertex_inside():
    # a thin bar across the U's notch: both ends lie in the U's arms, its middle does not
    bar = np.array([[-0.04, 0.02], [0.04, 0.02], [0.04, 0.03], [-0.04, 0.03]])
    assert all(point_in_polygon(v, U_SHAPE) for v in bar)
    assert not polygon_inside(bar, U_SHAPE)
    low_bar = bar - [0.0, 0.04]  # below the notch: wholly inside
    assert polygon_inside(low_bar, U_SHAPE)


def test_a_part_in_a_container_must_be_inside_its_inner_outline():
    # white container: 0.11 m square with 6 mm walls, so its floor is 0.098 m square
    box = at(0.40, 0.10)
    assert object_in_target("square", at(0.40, 0.10), "white_container", box)
    # 0.032 m square: its edge reaches 0.049 - 0.016 = 0.033 m from centre at most
    assert object_in_target("square", at(0.433, 0.10), "white_container", box)
    assert not object_in_target("square", at(0.434, 0.10), "white_container", box)
    # turned 45 degrees its half-diagonal is 0.0226 m, so the same offset now sticks out
    assert not object_in_target("square", at(0.433, 0.10, math.pi / 4), "white_container", box)
    assert object_in_target("square", at(0.40 + 0.049 - 0.0227, 0.10, math.pi / 4), "white_container", box)


def test_the_container_yaw_turns_its_floor():
    box = at(0.0, 0.0, math.pi / 4)
    region = target_region("black_container", 0.0, 0.0, math.pi / 4)
    # the floor's corner now lies on the x axis, at 0.049 * sqrt(2)
    assert np.max(region[:, 0]) == pytest.approx(0.049 * math.sqrt(2))
    # a 17 mm disc fits in the corner up to 0.049 * sqrt(2) - 0.017 * sqrt(2) = 0.0453 m out
    assert object_in_target("round", at(0.044, 0.0), "black_container", box)
    assert not object_in_target("round", at(0.047, 0.0), "black_container", box)
    assert not object_in_target("round", at(0.044, 0.0), "black_container", at(0.0, 0.0))  # unturned


def test_eid_is_the_mean_xy_distance():
    pairs = [((0.0, 0.0, 0.5), (0.003, 0.004, 0.0)), ((1.0, 1.0), (1.0, 1.01))]
    assert eid(pairs) == pytest.approx((0.005 + 0.01) / 2)
    with pytest.raises(ValueError):
        eid([])
