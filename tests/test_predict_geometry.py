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


def test_a_shape_symmetry_is_the_turns_that_map_its_outline_onto_itself() -> None:
    import math

    from mlmd.shapes import shape_of

    expected = {"square": 4, "pentagon": 5, "hexagon": 6, "flower": 5, "round": 48}
    assert {name: shape_of(name).symmetry for name in expected} == expected
    # a letter's catalogue outline is the hull of its strokes: a square
    assert shape_of("letter_e").symmetry == 4
    # every turn of the symmetry maps vertices onto vertices; half of one does not
    square = shape_of("square").outline
    for turn, maps in ((math.pi / 2, True), (math.pi / 4, False)):
        c, s = math.cos(turn), math.sin(turn)
        turned = square @ np.array([[c, s], [-s, c]])
        gaps = np.linalg.norm(turned[:, None] - square[None], axis=2).min(axis=1)
        assert (gaps.max() < 1e-9) == maps


def test_turned_like_is_the_nearest_yaw_that_lies_as_the_reference() -> None:
    import math

    from mlmd_plugins.predictors.geometry import turned_like

    # a square at 0.1 rad put on one at 1.0 rad: 1.0 - pi/2 is the nearest equivalent
    assert turned_like(0.1, 1.0, 4) == pytest.approx(1.0 - math.pi / 2)
    assert turned_like(0.9, 1.0, 4) == pytest.approx(1.0)
    # no symmetry: the reference itself, whatever the turn
    assert turned_like(-3.0, 1.0, 1) == pytest.approx(1.0)
    # a round part need not turn more than half a step
    assert abs(turned_like(0.3, 0.0, 48) - 0.3) <= math.pi / 48 + 1e-12
