"""Synthetic job folders: demo video, scene, ground truth, sources (issue 3)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from mlmd_plugins.synthetic.demo import hand_layers
from mlmd_plugins.synthetic.job import make_job, write_job_folder
from mlmd_plugins.synthetic.truth import GroundTruth, succeeded

from mlmd.components import ComponentContext, StageError
from mlmd.config import load_cell_config
from mlmd.model import JobRequest

CELL_PATH = Path(__file__).resolve().parent.parent / "cell_configs" / "sim_cell.yaml"


@pytest.fixture(scope="module")
def cell():
    return load_cell_config(CELL_PATH)


@pytest.fixture(scope="module")
def task6(cell, tmp_path_factory):
    folder = tmp_path_factory.mktemp("t6")
    return folder, write_job_folder(folder, 6, 3, "dim", cell, moved=True)


def test_job_folder_files_and_video(task6):
    folder, truth = task6
    for name in ("demo.mp4", "scene_rgb.png", "scene_depth.png", "job.yaml", "ground_truth.json"):
        assert (folder / name).is_file()
    cap = cv2.VideoCapture(str(folder / "demo.mp4"))
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(truth.fps)
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == truth.frame_count
    ok, frame = cap.read()
    cap.release()
    assert ok and frame.shape == (640, 640, 3)
    assert truth.video_type == "pick_in_order_restore" and 2 <= truth.duration_s <= 10.5
    assert len(truth.frame_poses) == truth.frame_count == len(truth.hand_visible)
    assert not truth.hand_visible[0] and not truth.hand_visible[-1] and any(truth.hand_visible)
    depth = cv2.imread(str(folder / "scene_depth.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and abs(float(np.median(depth[depth > 0])) - 450) < 2


def test_truth_round_trips_through_json(task6):
    folder, truth = task6
    assert GroundTruth.load(folder / "ground_truth.json") == truth


def test_task6_truth_order_keyframes_and_success(task6):
    _, truth = task6
    assert [p.container_id for p in truth.picks] == list(truth.container_order)
    assert sum(k.purpose == "after_place" for k in truth.key_frames) == 3
    for p in truth.picks:
        assert p.start_frame < p.pick_frame < p.place_frame <= p.end_frame
    scene = truth.current_scene
    item = next(o for o in scene.objects if o.category == "dragged")
    assert item.in_container == truth.container_order[-1]
    stops = [scene.by_id(c).position for c in truth.container_order]
    releases = [(item.id, (x, y, 0.0)) for x, y, _ in stops]
    final = {item.id: (stops[-1][0], stops[-1][1], 0.0)}
    assert succeeded(truth, final, releases)
    assert not succeeded(truth, final, releases[::-1])  # wrong order
    assert not succeeded(truth, final, [])  # never left
    # boxes of the current scene enclose each object's projected centre
    for o in scene.objects:
        x1, y1, x2, y2 = o.box
        assert x1 <= o.pixel_centre[0] <= x2 and y1 <= o.pixel_centre[1] <= y2


def test_hand_occludes_the_carried_object(cell):
    job = make_job(1, 11, "bright", cell, moved=False)
    carry = job.script.carries[0]
    objects, hand = job.script.objects_at((carry.pick + carry.place) / 2)
    held = carry.object_id + 1
    bare = job.demo_renderer.render(objects)
    layers = hand_layers(hand, job.script.demonstrator, job.demo_renderer.look, 0.45)
    covered = job.demo_renderer.render(objects, layers)
    seen_bare, seen_covered = (bare.ids == held).sum(), (covered.ids == held).sum()
    assert seen_bare > 200
    assert seen_covered < 0.3 * seen_bare


@pytest.mark.parametrize(("task", "seed"), [(4, 2), (6, 0), (6, 5)])
def test_at_a_pause_the_hand_leaves_the_object_in_view(cell, task, seed):
    # the operator's protocol: at each demonstrated position let go and hold still where
    # the camera sees the object (these seeds had the hand over or against it at 13 cm)
    from mlmd_plugins.synthetic.render import HAND_ID

    job = make_job(task, seed, "bright", cell)
    renderer = job.demo_renderer
    pauses = [c for c in job.script.carries if c.pause is not None]
    assert pauses
    for carry in pauses:
        objects, hand = job.script.objects_at(carry.pause)
        layers = hand_layers(hand, job.script.demonstrator, renderer.look, float(renderer.camera.centre[2]))
        bare, seen = renderer.render(objects, noise=False), renderer.render(objects, layers, noise=False)
        part = bare.ids == carry.object_id + 1
        assert (seen.ids == carry.object_id + 1).sum() == part.sum()
        away = cv2.distanceTransform((seen.ids != HAND_ID).astype(np.uint8), cv2.DIST_L2, 3)
        assert float(away[part].min()) > 20  # pixels between the hand and the object


def test_same_seed_same_bytes(cell, tmp_path):
    a = write_job_folder(tmp_path / "a", 1, 5, "bright", cell)
    b = write_job_folder(tmp_path / "b", 1, 5, "bright", cell)
    assert a == b
    for name in ("demo.mp4", "scene_rgb.png", "scene_depth.png", "ground_truth.json", "job.yaml"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    c = make_job(1, 6, "bright", cell)
    assert c.script.layout != make_job(1, 5, "bright", cell).script.layout


def test_task3_job_yaml_has_nouns(cell):
    job = make_job(3, 2, "bright", cell)
    assert len(job.script.layout.nouns) == 2


def test_synthetic_sources_render_then_read(cell, tmp_path):
    from mlmd_plugins.synthetic.sources import SyntheticDemoSource, SyntheticSceneSource

    context = ComponentContext(cell=cell, settings={}, data_dir=tmp_path / "data", name="synthetic")
    folder = tmp_path / "job"
    folder.mkdir()
    job = JobRequest("j1", folder, options={"task": 4, "seed": 9, "lighting": "dim"})
    capture = SyntheticSceneSource(context).capture(job)
    assert capture.rgb.shape == (640, 640, 3) and capture.depth_mm.dtype == np.uint16
    assert capture.camera_pose == cell.camera.pose.pose()
    stamp = (folder / "demo.mp4").stat().st_mtime_ns
    demo = SyntheticDemoSource(context).get_demo(job)
    assert (folder / "demo.mp4").stat().st_mtime_ns == stamp  # read back, not rendered again
    truth = GroundTruth.load(folder / "ground_truth.json")
    assert demo.frame_count == truth.frame_count and demo.fps == pytest.approx(truth.fps)
    assert truth.task == 4 and any(k.purpose == "pause" for k in truth.key_frames)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(StageError, match=r"options\.task"):
        SyntheticSceneSource(context).capture(JobRequest("j2", empty, options={"seed": 1}))


def test_a_visit_to_a_look_alike_container_counts_once_the_scene_has_moved(task6):
    import dataclasses

    _, truth = task6
    scene = truth.current_scene
    item = next(o for o in scene.objects if o.category == "dragged")
    first, second, home = (scene.by_id(c) for c in truth.container_order)
    spare = next(
        o for o in scene.objects if o.class_name.endswith("container") and o.id not in truth.container_order
    )
    # make the spare container look like the first stop (containers of a class look alike)
    objects = tuple(
        dataclasses.replace(o, class_name=first.class_name) if o.id == spare.id else o for o in scene.objects
    )
    moved = dataclasses.replace(truth, current_scene=dataclasses.replace(scene, objects=objects))

    def visits(*containers):
        return [(item.id, (c.position[0], c.position[1], 0.0)) for c in containers]

    final = {item.id: (home.position[0], home.position[1], 0.0)}
    assert succeeded(moved, final, visits(spare, second, home))
    assert not succeeded(moved, final, visits(home, second, home))  # home is no stop
    unmoved = dataclasses.replace(moved, scene_moved=False)  # places tell look-alikes apart
    assert not succeeded(unmoved, final, visits(spare, second, home))
    assert succeeded(unmoved, final, visits(first, second, home))
