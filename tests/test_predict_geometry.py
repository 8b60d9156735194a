"""The predictor's polygon tests, at many offsets at once."""

from __future__ import annotations

import numpy as np
import pytest
from mlmd_plugins.predictors.geometry import convex_hull, hulls_overlap, overlaps_at

SQUARE = np.array([[0.0, 0.0], [0.02, 0.0], [0.02, 0.02], [0.0, 0.02]])


def _intersect(a: np.ndarray, b: np.ndarray) -> bool:
    """Brute force for convex polygons: a vertex of one inside the other, or crossing edges."""

    def cross(u, v):
        return u[0] * v[1] - u[1] * v[0]

    def inside(p, poly):
        sides = [cross(poly[(i + 1) % len(poly)] - poly[i], p - poly[i]) for i in range(len(poly))]
        return all(c >= 0 for c in sides) or all(c <= 0 for c in sides)

    def crosses(p, q, r, s):
        d = cross(q - p, s - r)
        if abs(d) < 1e-15:
            return False
        t, u = cross(r - p, s - r) / d, cross(r - p, q - p) / d
        return 0 <= t <= 1 and 0 <= u <= 1

    if any(inside(p, b) for p in a) or any(inside(p, a) for p in b):
        return True
    return any(
        crosses(a[i], a[(i + 1) % len(a)], b[j], b[(j + 1) % len(b)])
        for i in range(len(a))
        for j in range(len(b))
    )


def test_overlaps_at_every_offset_agree_with_brute_force() -> None:
    rng = np.random.default_rng(3)
    for _ in range(200):
        a = convex_hull(rng.uniform(-0.02, 0.02, (6, 2)))
        b = convex_hull(rng.uniform(-0.03, 0.03, (7, 2)))
        offsets = rng.uniform(-0.06, 0.06, (10, 2))
        got = overlaps_at(a, offsets, b)
        assert got.tolist() == [_intersect(a + o, b) for o in offsets]
        assert got.tolist() == [hulls_overlap(a + o, b) for o in offsets]


def test_a_gap_keeps_polygons_apart_by_it() -> None:
    offsets = np.array([[0.025, 0.0], [0.035, 0.0], [0.0, -0.021]])
    # 5 mm, 15 mm and 1 mm apart
    assert overlaps_at(SQUARE, offsets, SQUARE, 0.0).tolist() == [False, False, False]
    assert overlaps_at(SQUARE, offsets, SQUARE, 0.01).tolist() == [True, False, True]


def _part(name: str, x: float, y: float, yaw: float):
    """A detected object as the detectors report it: a part at its top face, a container at
    its base with height 0."""
    from mlmd.model import Category, DetectedObject
    from mlmd.shapes import shape_of

    base = shape_of(name).container
    height = 0.0 if base else shape_of(name).height
    category = Category.BASE if base else Category.DRAGGED
    crop = np.zeros((1, 1, 3), np.uint8)
    return DetectedObject(
        name, category, 1.0, (0, 0, 1, 1), (0, 0), (x, y, height), height, (0, 0), yaw, crop
    )


def test_a_stack_takes_one_point_and_no_part_turns_more_than_it_must() -> None:
    from mlmd_plugins.predictors.geometry import container_slots, hulls_overlap

    box = _part("white_container", 0.40, 0.10, 0.3)
    parts = [_part("square", 0.30, -0.1, yaw) for yaw in (0.1, 0.7, -1.2)]
    slots = container_slots(box, parts, stack=True)
    assert slots is not None
    # all at the container's centre, each at its own yaw (at the centre any yaw fits)
    assert all(s[:2] == pytest.approx((0.40, 0.10), abs=1e-9) for s in slots)
    assert [s[2] for s in slots] == pytest.approx([0.1, 0.7, -1.2])
    # with a part beside the centre, the stack goes elsewhere: still one point, clear of it
    from mlmd_plugins.predictors.geometry import Footprint

    there = Footprint.of(_part("round", 0.43, 0.10, 0.0)).placed(0.43, 0.10, 0.0)
    moved = container_slots(box, parts, [there], stack=True)
    assert moved is not None and len({s[:2] for s in moved}) == 1
    assert moved[0][:2] != pytest.approx((0.40, 0.10), abs=1e-3)
    for part, (x, y, yaw) in zip(parts, moved, strict=True):
        assert not hulls_overlap(Footprint.of(part, 0.0).placed(x, y, yaw), there, 0.0)
    # side by side, the same parts take three points
    assert len({s[:2] for s in container_slots(box, parts)}) == 3


def test_a_stack_that_does_not_fit_is_laid_side_by_side() -> None:
    """Two squares, the second larger as detected, and a round part already in the
    container: the smaller goes to the corner farthest from the round one, where the larger
    does not fit on it; side by side both fit."""
    import dataclasses
    from types import SimpleNamespace

    from mlmd_plugins.predictors.geometry import container_slots
    from mlmd_plugins.predictors.grounded import _Steps

    box = _part("white_container", 0.40, 0.10, 0.0)
    small = _part("square", 0.30, -0.10, 0.0)
    big = dataclasses.replace(_part("square", 0.30, -0.05, 0.0), size=(0.04, 0.04))
    there = _part("round", 0.37, 0.07, 0.0)
    there = dataclasses.replace(there, position=(0.37, 0.07, there.position[2] + 0.003))  # on the floor
    assert container_slots(box, [small, big], [], stack=True) is not None
    steps = _Steps(SimpleNamespace(objects=(box, small, big, there)), 0.0, 0.0, 0.1)
    assert steps.stacks([1, 2])
    steps.into([1, 2], 0, "white_container")
    first, second = (s.place.position[:2] for s in steps.steps)
    assert first != second  # side by side: the stack did not fit
