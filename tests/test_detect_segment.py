"""Depth segmentation and shape templates of the opencv detector on hard cases: faces far
from the optical axis (sparse top-view cells), objects pushed against a taller wall, holes
at depth edges, the ragged edge of a measured face."""

from __future__ import annotations

import math

import numpy as np
import pytest
from mlmd_plugins.detectors import geometry
from mlmd_plugins.detectors.shape_features import build_templates, describe

from tests.test_detect_opencv import BLACK, detector, match
from tests.test_detect_scenes import Prism, draw_scene, sim_cell


def test_filled_holes_take_a_neighbours_height_never_a_mean() -> None:
    # a hole at a depth edge, its 8 neighbours half on the top face, half on the table
    heights = np.array([[0.025, 0.025, 0.025], [0.025, np.nan, 0.0], [0.0, 0.0, 0.0]], np.float32)
    assert geometry.fill_edge_holes(heights.copy())[1, 1] in (np.float32(0.0), np.float32(0.025))
    # with colour, the neighbour that looks like the missing pixel gives its height
    rgb = np.zeros((3, 3, 3), np.uint8)
    rgb[heights > 0.01] = (200, 40, 30)
    for look, want in (((200, 40, 30), 0.025), ((0, 0, 0), 0.0)):
        rgb[1, 1] = look
        assert geometry.fill_edge_holes(heights.copy(), rgb=rgb)[1, 1] == np.float32(want)
    # neighbours equally like it in colour (a dim E and the table in its slots): the
    # lowest surface, whichever comes first (the top face does, in the upper row)
    rgb[:] = (20, 12, 24)
    assert geometry.fill_edge_holes(heights.copy(), rgb=rgb)[1, 1] == np.float32(0.0)
    # too few valid neighbours: left missing rather than guessed
    sparse = np.full((3, 3), np.nan, np.float32)
    sparse[0, :] = 0.02
    assert np.isnan(geometry.fill_edge_holes(sparse)[1, 1])


def test_faces_far_from_the_axis_are_whole_regions() -> None:
    """Depth noise scatters off-axis pixels across the top-view grid; no part of a face
    may fall out of its region (it would dent the outline the classifier reads)."""
    cell = sim_cell()
    prisms = [
        Prism("round", 0.22, 0.24, colour=(230, 120, 30)),
        Prism("pentagon", 0.58, -0.24, 0.4, colour=(30, 60, 200)),
        Prism("hexagon", 0.22, -0.24, 0.1, colour=(40, 200, 60)),
    ]
    for seed in range(3):
        capture = draw_scene(prisms, seed=seed, noise_mm=0.8)
        heights = geometry.height_map(capture, cell.table.height)
        regions = geometry.segment(heights, capture, cell.table.height, geometry.Settings())
        assert len(regions) == len(prisms)
        for r in regions:
            x1, y1, x2, y2 = r.box()
            window = np.nan_to_num(heights[y1 - 3 : y2 + 3, x1 - 3 : x2 + 3], nan=0.0)
            top_face = np.abs(window - r.top) <= 0.002
            assert int((np.abs(r.heights - r.top) <= 0.002).sum()) >= top_face.sum() - 2


def test_an_object_against_a_containers_wall_is_split_off_by_its_top_face() -> None:
    inner = 0.055 - 0.006  # half the container's inside
    prisms = [
        Prism("black_container", 0.40, 0.0, colour=BLACK),
        Prism("letter_e", 0.40 + inner - 0.017, 0.0, z=0.002, colour=(30, 170, 190)),
        Prism("flower", 0.40, -inner + 0.019, 0.3, z=0.002, colour=(230, 200, 30)),
    ]
    scene = detector().detect(draw_scene(prisms, seed=3))
    assert sorted(o.class_name for o in scene.objects) == ["black_container", "flower", "letter_e"]
    for prism in prisms[1:]:
        obj = match(scene, prism)
        assert obj.class_name == prism.class_name
        assert math.hypot(obj.position[0] - prism.x, obj.position[1] - prism.y) < 0.002


def test_sampled_templates_have_a_measured_faces_ragged_edge() -> None:
    res = geometry.Settings().shape_resolution
    exact = build_templates(["pentagon", "flower"], res)
    sampled = build_templates(["pentagon", "flower"], res, pixel=0.43 / 466)
    again = build_templates(["pentagon", "flower"], res, pixel=0.43 / 466)
    assert all(np.array_equal(a.mean, b.mean) for a, b in zip(sampled, again, strict=True))
    solidity = 1  # index of the feature
    assert sampled[0].mean[solidity] < exact[0].mean[solidity] - 0.01
    # still far from the flower's: the two stay apart
    assert sampled[0].mean[solidity] - sampled[1].mean[solidity] > 0.05


def test_describe_rejects_a_mask_too_small_to_read() -> None:
    mask = np.zeros((10, 10), np.uint8)
    mask[4:6, 4:6] = 255
    assert describe(mask, 0.00025) is None


@pytest.mark.parametrize("light", [1.0, 0.3])
def test_touching_objects_of_one_height_on_the_table_stay_two_when_apart_by_a_gap(light: float) -> None:
    prisms = [
        Prism("square", 0.40, 0.0, colour=(200, 40, 30)),
        Prism("hexagon", 0.40, 0.016 + 0.018 + 0.004, 0.0, colour=(40, 200, 60)),
    ]
    scene = detector().detect(draw_scene(prisms, seed=1, light=light))
    assert sorted(o.class_name for o in scene.objects) == ["hexagon", "square"]


def test_touching_objects_of_one_height_are_told_apart_by_their_top_faces() -> None:
    # the pentagon's flat side (apothem 15.4 mm) against the round (radius 17 mm)
    prisms = [
        Prism("round", 0.40, 0.0, colour=(230, 120, 30)),
        Prism("pentagon", 0.40, 0.017 + 0.0154, colour=(30, 60, 200)),
    ]
    scene = detector().detect(draw_scene(prisms, seed=2))
    assert sorted(o.class_name for o in scene.objects) == ["pentagon", "round"]
    for prism in prisms:
        obj = match(scene, prism)
        assert math.hypot(obj.position[0] - prism.x, obj.position[1] - prism.y) < 0.002


def test_a_letter_e_in_a_dim_scene_keeps_its_slots() -> None:
    # the scene of a dim task-2 job (dim/task2/seed0034): the depth drops pixels in the E's
    # 5 mm slots, and in dim light they are the colour of the E's top face as often as of
    # the table below; filled from the top face, the E was read as an A
    from mlmd_plugins.synthetic.job import make_job, render_scene

    from mlmd.model import SceneCapture

    cell = sim_cell()
    job = make_job(2, 34, "dim", cell)
    frame, depth = render_scene(job)
    k, pose = cell.camera.intrinsics.intrinsics(), cell.camera.pose.pose()
    scene = detector().detect(SceneCapture(frame.rgb, depth, k, pose))
    assert sorted(o.class_name for o in scene.objects) == sorted(o.class_name for o in job.scene_objects)
