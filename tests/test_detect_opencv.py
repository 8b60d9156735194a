"""The classical detector and the shared geometry on scenes drawn with OpenCV."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from mlmd_plugins.detectors import geometry
from mlmd_plugins.detectors.opencv_detector import OpenCVDetector

from mlmd.camera import project
from mlmd.components import ComponentContext, StageError
from mlmd.config import ConfigError
from mlmd.model import Category, Pose, SceneCapture
from tests.test_detect_scenes import Prism, draw_scene, sim_cell

WHITE, BLACK = (235, 235, 230), (15, 15, 18)

# Every class of Table I, apart on the table, dragged objects at various yaws.
ALL_CLASSES = [
    Prism("white_container", 0.30, 0.17, 0.05, colour=WHITE),
    Prism("black_container", 0.30, -0.17, -0.08, colour=BLACK),
    Prism("square", 0.30, 0.0, 0.3),
    Prism("round", 0.40, 0.18, 0.0, colour=(40, 200, 60)),
    Prism("flower", 0.40, 0.08, 0.7, colour=(230, 200, 30)),
    Prism("pentagon", 0.40, -0.02, 1.1, colour=(30, 60, 200)),
    Prism("hexagon", 0.40, -0.12, 0.2, colour=(200, 90, 20)),
    Prism("letter_g", 0.50, 0.12, 0.4, colour=(160, 50, 170)),
    Prism("letter_e", 0.50, 0.0, -0.9, colour=(30, 170, 190)),
    Prism("letter_a", 0.50, -0.12, 2.0, colour=(230, 120, 150)),
]


def detector(settings=None, cell=None) -> OpenCVDetector:
    cell = cell or sim_cell()
    d = OpenCVDetector(ComponentContext(cell, settings or {}, Path("/tmp"), "opencv"))
    d.configure()
    return d


def match(scene, prism: Prism):
    return min(scene.objects, key=lambda o: math.hypot(o.position[0] - prism.x, o.position[1] - prism.y))


def test_every_class_is_found_with_its_class_and_category() -> None:
    scene = detector().detect(draw_scene(ALL_CLASSES))
    assert len(scene.objects) == len(ALL_CLASSES)
    cell = sim_cell()
    for prism in ALL_CLASSES:
        obj = match(scene, prism)
        assert obj.class_name == prism.class_name
        assert obj.category == cell.classes[prism.class_name]
        assert 0.0 < obj.score <= 1.0


@pytest.mark.parametrize("light", [1.0, 0.35])
def test_positions_and_heights_are_within_a_millimetre(light: float) -> None:
    scene = detector().detect(draw_scene(ALL_CLASSES, seed=3, light=light))
    for prism in ALL_CLASSES:
        obj = match(scene, prism)
        assert math.hypot(obj.position[0] - prism.x, obj.position[1] - prism.y) < 0.001, prism
        if obj.category == Category.BASE:
            assert obj.height == 0.0 and obj.position[2] == 0.0  # paper 3.2: base objects get 0
        else:
            assert obj.height == pytest.approx(prism.top, abs=0.001)
            assert obj.position[2] == pytest.approx(prism.top, abs=0.001)


def test_pixel_centre_box_size_yaw_and_crop() -> None:
    prism = Prism("square", 0.45, -0.05, 0.3)
    capture = draw_scene([prism])
    (obj,) = detector().detect(capture).objects
    u, v, _ = project(np.array([obj.position]), capture.intrinsics, capture.camera_pose)[0]
    assert obj.pixel_centre == pytest.approx((u, v), abs=1e-6)
    x1, y1, x2, y2 = obj.box
    assert x1 < u < x2 and y1 < v < y2
    assert (x2 - x1) == pytest.approx(0.032 * math.sqrt(2) * math.cos(math.pi / 4 - 0.3) * 466 / 0.425, abs=3)
    assert obj.size == pytest.approx((0.032, 0.032), abs=0.002)  # fillPoly draws edge pixels in
    # a square's yaw is defined modulo 90 degrees
    assert min(abs((obj.yaw - 0.3 + math.pi / 4) % (math.pi / 2) - math.pi / 4), 1) < math.radians(2)
    assert obj.crop.ndim == 3 and obj.crop.shape[2] == 3
    assert obj.crop.shape[0] >= y2 - y1 and obj.crop.shape[1] >= x2 - x1


def test_objects_inside_a_container_are_found_apart_from_it() -> None:
    prisms = [
        Prism("black_container", 0.40, 0.0, colour=BLACK),
        Prism("round", 0.385, 0.02, z=0.002, colour=(230, 200, 30)),
        Prism("hexagon", 0.42, -0.025, z=0.002, colour=(30, 60, 200)),
    ]
    scene = detector().detect(draw_scene(prisms, seed=5))
    assert sorted(o.class_name for o in scene.objects) == ["black_container", "hexagon", "round"]
    inner = match(scene, prisms[1])
    assert inner.height == pytest.approx(0.027, abs=0.001)  # its top above the table


def test_the_class_table_decides_the_category() -> None:
    cell = sim_cell()
    cell = dataclasses.replace(cell, classes={**cell.classes, "square": Category.BASE})
    (obj,) = detector(cell=cell).detect(draw_scene([Prism("square", 0.4, 0.0)])).objects
    assert obj.category == Category.BASE and obj.height == 0.0


def test_only_the_configured_classes_are_reported() -> None:
    cell = sim_cell()
    only = {k: v for k, v in cell.classes.items() if k in ("square", "round")}
    d = detector(cell=dataclasses.replace(cell, classes=only))
    scene = d.detect(draw_scene([Prism("square", 0.35, 0.0), Prism("hexagon", 0.45, 0.0)]))
    assert {o.class_name for o in scene.objects} <= {"square", "round"}


def test_an_empty_table_has_no_objects() -> None:
    assert detector().detect(draw_scene([], seed=9)).objects == ()


def test_a_class_without_a_catalogue_shape_is_a_config_error() -> None:
    cell = sim_cell()
    cell = dataclasses.replace(cell, classes={**cell.classes, "gizmo": Category.DRAGGED})
    with pytest.raises(ConfigError, match="gizmo"):
        detector(cell=cell)


@pytest.mark.parametrize(
    ("settings", "key"),
    [
        ({"min_height_mm": "high"}, "min_height_mm"),
        ({"colour": 1}, "colour"),
        ({"appearance": {"a": "pink"}}, "a"),
    ],
)
def test_bad_settings_name_their_key(settings, key) -> None:
    with pytest.raises(ConfigError, match=key):
        detector(settings)


def test_a_depth_image_of_the_wrong_size_is_a_stage_error() -> None:
    capture = draw_scene([])
    bad = dataclasses.replace(capture, depth_mm=capture.depth_mm[:100])
    with pytest.raises(StageError, match="depth image"):
        detector().detect(bad)


def test_eq2_heights_hold_for_a_tilted_camera() -> None:
    """A plane 30 mm above the table seen by a camera tilted 20 degrees reads 30 mm."""
    cell = sim_cell()
    k = cell.camera.intrinsics.intrinsics()
    pose = Pose.from_xyz_rpy((0.40, 0.0, 0.45), (math.radians(160), 0.0, math.radians(-90)))
    maps = geometry.camera_maps(k, pose, 0.0)
    # depth of the plane z = 0.03 along each pixel's ray, from the table's depth there
    cam_z = 0.45
    depth_m = maps.table_depth * (cam_z - 0.03) / cam_z
    capture = SceneCapture(
        np.zeros((k.height, k.width, 3), np.uint8), np.round(depth_m * 1000).astype(np.uint16), k, pose
    )
    heights = geometry.height_map(capture, 0.0)
    assert np.nanmedian(heights) == pytest.approx(0.03, abs=0.0005)
    assert maps.vertical.min() < 0.99  # the tilt factor is in play


def test_robust_height_ignores_holes_and_outliers() -> None:
    mask = np.zeros((40, 40), np.uint8)
    mask[5:35, 5:35] = 255
    heights = np.full((40, 40), 0.025, np.float32)
    rng = np.random.default_rng(0)
    heights[rng.random(heights.shape) < 0.1] = np.nan
    heights[10:12, 10:30] = 0.2  # flying pixels
    assert geometry.robust_height(mask, heights) == pytest.approx(0.025, abs=1e-6)


def test_activation_computes_the_camera_maps_the_first_scene_needs() -> None:
    geometry.camera_maps.cache_clear()
    d = detector()
    d.activate()
    assert geometry.camera_maps.cache_info().currsize == 1
    d.detect(draw_scene([Prism("square", 0.40, 0.05, 0.3)]))
    info = geometry.camera_maps.cache_info()
    assert info.currsize == 1 and info.hits >= 1  # the first scene found them computed
