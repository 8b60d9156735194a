"""The opencv detector on captures without depth (demo key frames): colour segmentation."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from mlmd_plugins.detectors.colour_segment import has_depth, table_model

from mlmd.camera import project
from mlmd.config import ConfigError
from mlmd.model import Category, SceneCapture
from mlmd.shapes import shape_of
from tests.test_detect_opencv import ALL_CLASSES, detector, match
from tests.test_detect_scenes import Prism, draw_scene


def depthless(capture: SceneCapture) -> SceneCapture:
    return dataclasses.replace(capture, depth_mm=np.zeros_like(capture.depth_mm))


def expected_z(prism: Prism, inside: Prism | None = None) -> float:
    """Where the detector puts an object without depth: on the table (or the container's
    floor) plus the class's catalogue height; base objects on the table."""
    shape = shape_of(prism.class_name)
    if shape.container:
        return 0.0
    floor = shape_of(inside.class_name).floor if inside else 0.0
    return floor + shape.height


@pytest.mark.parametrize("light", [1.0, 0.4])
def test_every_class_is_found_without_depth_at_its_place(light: float) -> None:
    scene = detector().detect(depthless(draw_scene(ALL_CLASSES, light=light)))
    assert len(scene.objects) == len(ALL_CLASSES)
    for prism in ALL_CLASSES:
        obj = match(scene, prism)
        assert obj.class_name == prism.class_name
        # drawn scenes show a container's sides from half its height only, which the sweep
        # (made for sides down to the table) over-corrects by a few millimetres
        limit = 0.004 if shape_of(prism.class_name).container else 0.002
        assert math.hypot(obj.position[0] - prism.x, obj.position[1] - prism.y) < limit
        assert obj.position[2] == pytest.approx(expected_z(prism), abs=1e-9)
        base = obj.category == Category.BASE
        assert obj.height == pytest.approx(0.0 if base else shape_of(prism.class_name).height)
        assert obj.crop.size > 0


def test_objects_inside_a_container_are_found_apart_from_it_without_depth() -> None:
    container = Prism("white_container", 0.40, 0.05, 0.1, colour=(235, 235, 230))
    floor = shape_of("white_container").floor
    inside = [
        Prism("pentagon", 0.38, 0.03, 0.4, colour=(30, 60, 200), z=floor),
        Prism("square", 0.425, 0.075, 0.2, colour=(200, 40, 30), z=floor),
    ]
    outside = Prism("round", 0.40, -0.12, colour=(40, 200, 60))
    scene = detector().detect(depthless(draw_scene([container, *inside, outside])))
    assert sorted(o.class_name for o in scene.objects) == ["pentagon", "round", "square", "white_container"]
    for prism in inside:
        obj = match(scene, prism)
        assert obj.class_name == prism.class_name
        assert math.hypot(obj.position[0] - prism.x, obj.position[1] - prism.y) < 0.002
        assert obj.position[2] == pytest.approx(expected_z(prism, container))
    assert match(scene, outside).position[2] == pytest.approx(expected_z(outside))


def _arm(capture: SceneCapture, colour=(190, 140, 110)) -> SceneCapture:
    """A forearm and hand: a wide band from the image's right border onto the table."""
    rgb = capture.rgb.copy()
    cv2.fillPoly(
        rgb, [np.array([[640, 250], [640, 340], [420, 330], [380, 300], [420, 270]], np.int32)], colour
    )
    return dataclasses.replace(capture, rgb=rgb)


def test_an_arm_coming_in_from_the_border_is_not_an_object() -> None:
    prisms = [Prism("square", 0.30, 0.15, 0.3), Prism("round", 0.30, -0.15, colour=(40, 200, 60))]
    scene = detector().detect(_arm(depthless(draw_scene(prisms))))
    assert sorted(o.class_name for o in scene.objects) == ["round", "square"]


def test_blobs_that_match_no_catalogue_shape_are_not_objects() -> None:
    capture = depthless(draw_scene([Prism("hexagon", 0.45, 0.0, colour=(200, 90, 20))]))
    rgb = capture.rgb.copy()
    cv2.rectangle(rgb, (150, 150), (156, 215), (30, 170, 190), -1)  # a thin stick, 7 x 66 px
    cv2.circle(rgb, (480, 480), 55, (230, 200, 30), -1)  # a disc far larger than any object
    scene = detector().detect(dataclasses.replace(capture, rgb=rgb))
    assert [o.class_name for o in scene.objects] == ["hexagon"]


def test_a_capture_with_depth_still_reads_heights_from_depth() -> None:
    tall = Prism("square", 0.40, 0.0, 0.2, height=0.040)
    capture = draw_scene([tall])
    with_depth = detector().detect(capture).objects
    without = detector().detect(depthless(capture)).objects
    assert [o.class_name for o in with_depth] == [o.class_name for o in without] == ["square"]
    assert with_depth[0].height == pytest.approx(0.040, abs=0.002)  # eq. (2)
    assert without[0].height == pytest.approx(shape_of("square").height)  # the catalogue's


def test_nearly_empty_depth_counts_as_no_depth() -> None:
    depth = np.zeros((640, 640), np.uint16)
    assert not has_depth(depth)
    depth[::40, ::40] = 450  # a few stray readings
    assert not has_depth(depth)
    depth[:, :] = 450
    assert has_depth(depth)


def test_the_table_model_follows_a_light_gradient() -> None:
    h = w = 640
    ramp = np.linspace(0.6, 1.4, w, dtype=np.float32)[None, :, None]
    image = np.broadcast_to(np.array([40.0, 80.0, 60.0], np.float32) * ramp, (h, w, 3)).copy()
    image[200:300, 200:300] = (220, 220, 215)  # an object does not bend the table's level
    model = table_model(image)
    expected = float(np.linalg.norm([40.0, 80.0, 60.0]))
    assert model.level[100, 20] == pytest.approx(expected * ramp[0, 20, 0], rel=0.03)
    assert model.level[250, 250] == pytest.approx(expected * ramp[0, 250, 0], rel=0.03)
    assert np.dot(model.direction, [40, 80, 60]) / expected == pytest.approx(1.0, abs=1e-3)


@pytest.mark.parametrize(
    "key", ["colour_chroma", "colour_light_ratio", "colour_dark_ratio", "max_shape_distance"]
)
def test_bad_colour_settings_name_their_key(key: str) -> None:
    with pytest.raises(ConfigError, match=key):
        detector({key: "much"})


def _rendered(objects, lighting: str, table_kind: str, seed: int, **look) -> tuple[SceneCapture, tuple]:
    """A depthless capture of ``objects`` rendered by the synthetic cell, and the camera."""
    from mlmd_plugins.synthetic.camera import CameraModel
    from mlmd_plugins.synthetic.render import Renderer, sample_look

    from tests.test_detect_scenes import sim_cell

    cell = sim_cell()
    rng = np.random.default_rng(seed)
    look = dataclasses.replace(sample_look(rng, lighting), table_kind=table_kind, **look)
    frame = Renderer(CameraModel.from_cell(cell), look, cell.table.height, cell.table).render(objects)
    k, pose = cell.camera.intrinsics.intrinsics(), cell.camera.pose.pose()
    return SceneCapture(frame.rgb, np.zeros(frame.rgb.shape[:2], np.uint16), k, pose), (k, pose)


def _synthetic_frame(lighting: str, table_kind: str, seed: int):
    from mlmd_plugins.synthetic.scene import PlacedObject

    floor = shape_of("black_container").floor
    objects = (
        PlacedObject(0, "black_container", 0.33, 0.12, 0.1, 1.0, 0.03, (0.07, 0.07, 0.08)),
        PlacedObject(1, "white_container", 0.46, -0.12, -0.2, 1.0, 0.03, (0.9, 0.9, 0.88)),
        PlacedObject(2, "flower", 0.33, 0.12, 0.5, 1.0, 0.02, (0.95, 0.8, 0.12), z=floor),
        PlacedObject(3, "letter_e", 0.48, 0.10, 1.0, 1.0, 0.015, (0.12, 0.30, 0.78)),
        PlacedObject(4, "hexagon", 0.30, -0.10, 0.3, 1.0, 0.025, (0.80, 0.12, 0.10)),
    )
    capture, camera = _rendered(objects, lighting, table_kind, seed)
    return capture, objects, camera


@pytest.mark.parametrize(
    ("lighting", "table_kind"), [("bright", "breadboard"), ("dim", "cutting_mat"), ("dim", "wood")]
)
def test_a_synthetic_frame_without_depth(lighting: str, table_kind: str) -> None:
    capture, objects, (k, pose) = _synthetic_frame(lighting, table_kind, seed=3)
    scene = detector().detect(capture)
    assert sorted(o.class_name for o in scene.objects) == sorted(o.class_name for o in objects)
    for truth in objects:
        # an object inside a container shares its centre: the nearest of its class
        same = [o for o in scene.objects if o.class_name == truth.class_name]
        obj = min(same, key=lambda o: math.hypot(o.position[0] - truth.x, o.position[1] - truth.y))
        limit = 0.012 if truth.is_container else 0.004  # containers: shadows blur their edge
        assert math.hypot(obj.position[0] - truth.x, obj.position[1] - truth.y) < limit
    # the pixel centre is the position's projection
    u, v, _ = project(np.array([scene.objects[0].position]), k, pose)[0]
    assert scene.objects[0].pixel_centre == pytest.approx((u, v), abs=1e-6)


def _shadow(capture: SceneCapture, prism: Prism, factor: float = 0.55) -> SceneCapture:
    """The demonstrator's hand's shadow: everything on one side of a line through the
    object's centre (soft-edged), the table, the container and the object alike, darker."""
    u, v, _ = project(np.array([[prism.x, prism.y, prism.top]]), capture.intrinsics, capture.camera_pose)[0]
    h, w = capture.rgb.shape[:2]
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float32)
    side = np.clip(((uu - u) + 0.6 * (vv - v)) / 4.0 + 0.5, 0.0, 1.0)  # 0 lit .. 1 shaded
    gain = 1.0 - (1.0 - factor) * side
    rgb = np.clip(capture.rgb * gain[..., None], 0, 255).astype(np.uint8)
    return dataclasses.replace(capture, rgb=rgb)


@pytest.mark.parametrize("name", ["letter_e", "flower", "square"])
def test_a_shadow_across_an_object_in_a_container_keeps_its_class(name: str) -> None:
    # a shadow halves the top face's brightness: the lit part alone is another shape, the
    # silhouette's geometry still gives the top face
    container = Prism("white_container", 0.40, 0.05, 0.1, colour=(235, 235, 230))
    part = Prism(name, 0.40, 0.05, 0.3, colour=(230, 110, 20), z=shape_of("white_container").floor)
    scene = detector().detect(depthless(_shadow(draw_scene([container, part]), part)))
    assert sorted(o.class_name for o in scene.objects) == sorted([name, "white_container"])


def _nearest(scene, truth):
    same = [o for o in scene.objects if o.class_name == truth.class_name]
    assert same, f"no {truth.class_name} found"
    return min(same, key=lambda o: math.hypot(o.position[0] - truth.x, o.position[1] - truth.y))


@pytest.mark.parametrize("lighting", ["bright", "dim"])
@pytest.mark.parametrize(
    ("name", "colour"), [("flower", (0.94, 0.47, 0.61)), ("pentagon", (0.95, 0.55, 0.25))]
)
def test_a_pale_part_in_a_white_container_is_found_without_depth(lighting, name, colour) -> None:
    # a pink or orange part on a white floor is within the container's own colour
    # tolerance (which allows for its shaded walls); against the floor's colour it is not
    from mlmd_plugins.synthetic.scene import PlacedObject

    floor = shape_of("white_container").floor
    objects = (
        PlacedObject(0, "white_container", 0.40, 0.05, 0.1, 1.0, 0.03, (0.88, 0.9, 0.87)),
        PlacedObject(1, name, 0.39, 0.04, 0.6, 1.0, 0.02, colour, z=floor),
    )
    capture, _ = _rendered(objects, lighting, "cutting_mat", seed=5)
    scene = detector().detect(capture)
    assert sorted(o.class_name for o in scene.objects) == sorted([name, "white_container"])
    part = _nearest(scene, objects[1])
    assert math.hypot(part.position[0] - 0.39, part.position[1] - 0.04) < 0.004


@pytest.mark.parametrize("lighting", ["bright", "dim"])
def test_black_containers_joined_by_their_shadows_are_found_apart(lighting: str) -> None:
    # a low light casts long shadows, as dark as a black container on the table's colour:
    # joined, a container and its shadow are too large for one, two containers one
    from mlmd_plugins.synthetic.scene import PlacedObject

    black = (0.07, 0.07, 0.08)
    objects = (
        PlacedObject(0, "black_container", 0.33, 0.10, 0.1, 1.0, 0.03, black),
        PlacedObject(1, "black_container", 0.33, -0.055, -0.05, 1.0, 0.03, black),
        PlacedObject(2, "black_container", 0.52, 0.0, 0.3, 1.0, 0.03, black),
    )
    look = {"light_elevation": 0.75, "light_azimuth": 1.3, "shadow_strength": 0.6}
    capture, _ = _rendered(objects, lighting, "cutting_mat", seed=7, **look)
    scene = detector().detect(capture)
    assert [o.class_name for o in scene.objects] == ["black_container"] * 3
    for truth in objects:
        obj = _nearest(scene, truth)
        assert math.hypot(obj.position[0] - truth.x, obj.position[1] - truth.y) < 0.012


def _through_video(rgb: np.ndarray, folder: Path) -> np.ndarray:
    """The frame as a demo video holds it: mp4v's chroma subsampling and quantisation."""
    from mlmd_plugins.synthetic.job import write_video

    path = folder / "frame.mp4"
    write_video(path, [rgb, rgb], 15.0, (rgb.shape[1], rgb.shape[0]))
    cap = cv2.VideoCapture(str(path))
    frames = []
    while (read := cap.read())[0]:
        frames.append(cv2.cvtColor(read[1], cv2.COLOR_BGR2RGB))
    cap.release()
    return frames[-1]


def _demo_job(task: int, seed: int, lighting: str):
    """A synthetic job of the simulated cell (its demo script and renderer)."""
    from mlmd_plugins.synthetic.job import make_job

    from tests.test_detect_scenes import sim_cell

    return make_job(task, seed, lighting, sim_cell())


def _demo_frame(job, t: float | None = None, video: Path | None = None):
    """The job's demo frame at time ``t`` (None: its last, the hand gone), rendered as the
    demo video's is (and passed through an mp4v video in folder ``video``), as a depthless
    capture, with the objects in it."""
    from mlmd_plugins.synthetic.hand import hand_layers

    from tests.test_detect_scenes import sim_cell

    objects, hand = job.script.objects_at(job.script.duration if t is None else t)
    renderer = job.demo_renderer
    height = float(renderer.camera.centre[2])
    layers = hand_layers(hand, job.script.demonstrator, renderer.look, height) if hand is not None else []
    rgb = renderer.render(objects, layers).rgb
    if video is not None:
        rgb = _through_video(rgb, video)
    cell = sim_cell()
    k, pose = cell.camera.intrinsics.intrinsics(), cell.camera.pose.pose()
    return SceneCapture(rgb, np.zeros(rgb.shape[:2], np.uint16), k, pose), objects


def _assert_found_at(scene, truth, limit: float) -> None:
    found = _nearest(scene, truth)
    assert math.hypot(found.position[0] - truth.x, found.position[1] - truth.y) < limit


def test_a_pale_part_against_a_white_container_wall_is_found_in_a_demo_pause() -> None:
    # the second stop of a synthetic task-6 demo: a grey-lilac round lies in a corner of a
    # white container, hardly off the floor's colour, only darker, like the shaded faces
    # of the walls it touches; joined to them it was no object
    job = _demo_job(6, 9, "bright")
    carry = [c for c in job.script.carries if c.pause is not None][1]
    capture, objects = _demo_frame(job, carry.pause)
    scene = detector().detect(capture)
    _assert_found_at(scene, next(o for o in objects if o.id == carry.object_id), 0.004)


def test_a_black_container_a_quarter_darker_than_a_dark_table_is_found_without_depth() -> None:
    # a demo's last frame (bright/task1/seed0008): a black container on a dark grey
    # breadboard, its floor at 0.6 of the table's brightness, a blue part in it
    from mlmd_plugins.synthetic.scene import PlacedObject

    floor = shape_of("black_container").floor
    objects = (
        PlacedObject(0, "black_container", 0.436, 0.194, -0.03, 1.0, 0.03, (0.096, 0.087, 0.108)),
        PlacedObject(1, "white_container", 0.298, -0.083, 0.03, 1.0, 0.03, (0.88, 0.87, 0.87)),
        PlacedObject(2, "letter_e", 0.425, 0.198, -2.97, 0.92, 0.015, (0.086, 0.297, 0.801), z=floor),
        PlacedObject(3, "round", 0.497, -0.05, -0.35, 1.0, 0.025, (0.13, 0.625, 0.18)),
    )
    look = {
        "exposure": 1.02, "ambient": 0.47, "diffuse": 0.55, "light_azimuth": -1.15,
        "light_elevation": 1.22, "shadow_strength": 0.62, "table_tone": (0.133, 0.130, 0.138),
    }  # fmt: skip
    capture, _ = _rendered(objects, "bright", "breadboard", seed=8, **look)
    scene = detector().detect(capture)
    assert sorted(o.class_name for o in scene.objects) == sorted(o.class_name for o in objects)
    for truth in objects:
        obj = _nearest(scene, truth)
        limit = 0.012 if truth.is_container else 0.004
        assert math.hypot(obj.position[0] - truth.x, obj.position[1] - truth.y) < limit


def test_a_grey_part_beside_a_light_streak_of_wood_grain_keeps_its_shape(tmp_path: Path) -> None:
    # the last frame of a dim task-2 demo (dim/task2/seed0044): a grey square on wood,
    # beside it a streak of grain 1.3 times as light as the smooth table model, as light as
    # a part; joined to it, the square was no catalogue shape and the demo lost it
    capture, objects = _demo_frame(_demo_job(2, 44, "dim"), video=tmp_path)
    scene = detector().detect(capture)
    _assert_found_at(scene, next(o for o in objects if o.class_name == "square"), 0.004)


def test_a_part_in_a_white_container_half_in_the_arms_shadow_is_found_in_a_demo_pause(tmp_path: Path) -> None:
    # the first stop of a synthetic task-6 demo (bright/task6/seed0027): the arm's shadow
    # falls across a white container's floor, which is then too dark to be the container's
    # and too grey to be foreground; the bay it cuts, with the orange flower on the wood's
    # hue in it, added 25.3 % to the container's outline, just over the bay limit, and the
    # flower was outside every container and like the table. (The container itself, its
    # outline clipped by the shadow, is a square with a corner cut: its shape distance is
    # close to the limit of 60, under it in the video's frame, 61.8 in the bare render.)
    job = _demo_job(6, 27, "bright")
    carry = next(c for c in job.script.carries if c.pause is not None)
    capture, objects = _demo_frame(job, carry.pause, video=tmp_path)
    scene = detector().detect(capture)
    _assert_found_at(scene, next(o for o in objects if o.id == carry.object_id), 0.004)
    _assert_found_at(scene, next(o for o in objects if o.class_name == "white_container"), 0.012)


@pytest.mark.parametrize(("task", "seed"), [(6, 29), (2, 15)])
def test_a_dim_hexagon_in_a_demo_frame_is_no_flower(task: int, seed: int, tmp_path: Path) -> None:
    # the first frames of dim demos (dim/task6/seed0029: in a black container; dim/task2/
    # seed0015: green on a green mat): blurred and compressed, the hexagon's corners round
    # off; against the sharp catalogue polygon it read as a flower, against the polygon as
    # the camera samples it (its pixel lattice, a ragged edge), as a hexagon
    capture, objects = _demo_frame(_demo_job(task, seed, "dim"), 0.0, video=tmp_path)
    scene = detector().detect(capture)
    _assert_found_at(scene, next(o for o in objects if o.class_name == "hexagon"), 0.004)
