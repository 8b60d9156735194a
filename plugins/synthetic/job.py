"""One synthetic job: its demo video, the current RGB-D scene and the ground truth of both.

Everything follows from (task, seed, lighting): the same three give the same bytes.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import yaml

from mlmd.config import CellConfig
from mlmd.jobfiles import JOB_YAML, SCENE_DEPTH, SCENE_RGB
from mlmd.model import video_type_of_task

from .camera import CameraModel
from .demo import FPS_CHOICES, DemoScript, frame_count, hand_in_view, plan_demo, render_demo
from .hand import sample_demonstrator
from .layouts import current_scene, goals, make_layout
from .render import LIGHTINGS, Frame, Look, Renderer, sample_look, sensor_depth
from .scene import PlacedObject, is_inside
from .truth import GroundTruth, KeyFrame, ObjectTruth, PickPlaceTruth, SceneTruth

DEMO_FILE = "demo.mp4"
TRUTH_FILE = "ground_truth.json"
FOURCC = "mp4v"  # OpenCV here writes mp4v, not H.264


def job_rng(task: int, seed: int, lighting: str) -> np.random.Generator:
    """The random stream of one job: distinct for every (task, seed, lighting)."""
    return np.random.default_rng([int(seed), int(task), LIGHTINGS.index(lighting)])


def scene_truth(
    objects: Sequence[PlacedObject], frame: Frame, camera: CameraModel, look: Look, category_of
) -> SceneTruth:
    """Ground truth of one view: poses, boxes of the visible pixels, pixel centres."""
    containers = [o for o in objects if o.is_container]
    out = []
    for o in sorted(objects, key=lambda o: o.id):
        ys, xs = np.nonzero(frame.ids == o.id + 1)
        box = (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1) if len(xs) else None
        uv, _ = camera.project(np.array([[o.x, o.y, o.top]]))
        u, v = uv[0]
        host = next(
            (c.id for c in containers if c.id != o.id and not o.is_container and is_inside(o, c)), None
        )
        out.append(
            ObjectTruth(
                id=o.id,
                class_name=o.class_name,
                category=category_of(o.class_name),
                position=(o.x, o.y, o.top),
                z=o.z,
                yaw=o.yaw,
                scale=o.scale,
                height=o.height,
                colour=o.colour,
                box=box,
                pixel_centre=(float(u), float(v)),
                in_container=host,
            )
        )
    return SceneTruth(tuple(out), look)


def _category_of(cell: CellConfig):
    def category(name: str) -> str:
        return str(cell.classes[name].value) if name in cell.classes else "dragged"

    return category


@dataclasses.dataclass
class SyntheticJob:
    """A job ready to be written: the script, both renderers, the scene objects and moved flag."""

    task: int
    seed: int
    lighting: str
    cell: CellConfig
    script: DemoScript
    fps: float
    demo_renderer: Renderer
    scene_renderer: Renderer
    scene_objects: tuple[PlacedObject, ...]
    moved: bool
    rng: np.random.Generator

    @property
    def camera(self) -> CameraModel:
        return self.demo_renderer.camera


def make_job(
    task: int, seed: int, lighting: str, cell: CellConfig, moved: bool | None = None
) -> SyntheticJob:
    """Draw a job of ``task``: layout, demonstrator, looks, timeline and the current scene.

    ``moved`` forces whether the current scene's objects were moved since the demo
    (drawn at random, half the time, when None).
    """
    if lighting not in LIGHTINGS:
        raise ValueError(f"lighting must be one of {LIGHTINGS}, got {lighting!r}")
    rng = job_rng(task, seed, lighting)
    camera = CameraModel.from_cell(cell)
    layout = make_layout(task, rng)
    who = sample_demonstrator(rng, (float(camera.centre[0]), float(camera.centre[1])))
    look = sample_look(rng, lighting)
    # the scene is shot later in the same cell: same table, light drifted a little
    scene_look = dataclasses.replace(
        sample_look(rng, lighting),
        table_kind=look.table_kind,
        table_tone=look.table_tone,
        table_phase=look.table_phase,
    )
    script = plan_demo(layout, rng, who)
    fps = float(rng.choice(FPS_CHOICES))
    if moved is None:
        moved = bool(rng.random() < 0.5)
    objects = current_scene(layout, rng, moved)
    table_z = cell.table.height
    return SyntheticJob(
        task,
        seed,
        lighting,
        cell,
        script,
        fps,
        Renderer(camera, look, table_z, cell.table),
        Renderer(camera, scene_look, table_z, cell.table),
        objects,
        moved,
        rng,
    )


def render_scene(job: SyntheticJob) -> tuple[Frame, np.ndarray]:
    """The current scene: the rendered frame and its 16-bit sensor depth (mm)."""
    frame = job.scene_renderer.render(job.scene_objects)
    return frame, sensor_depth(frame.depth, job.rng)


def write_video(path: Path, frames, fps: float, size: tuple[int, int]) -> None:
    """Write RGB frames to ``path`` with OpenCV's mp4v codec."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*FOURCC), fps, size)
    if not writer.isOpened():
        raise RuntimeError(f"{path}: OpenCV cannot write {FOURCC} video here")
    try:
        for rgb in frames:
            writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    finally:
        writer.release()


def write_demo(job: SyntheticJob, path: Path, scene: Frame | None = None) -> GroundTruth:
    """Render and write the demo video; return the ground truth of the whole job
    (``scene``: the current scene's frame, rendered here when not given)."""
    poses: list[tuple[tuple[float, float, float, float], ...]] = []
    visible: list[bool] = []
    first: Frame | None = None
    last: tuple[Frame, list[PlacedObject]] | None = None
    ids = tuple(sorted(o.id for o in job.script.layout.objects))

    def frames():
        nonlocal first, last
        for frame, objects in render_demo(job.script, job.demo_renderer, job.fps):
            by_id = {o.id: o for o in objects}
            poses.append(tuple((by_id[i].x, by_id[i].y, by_id[i].z, by_id[i].yaw) for i in ids))
            visible.append(hand_in_view(frame))
            if first is None:
                first = frame
            last = (frame, objects)
            yield frame.rgb

    write_video(path, frames(), job.fps, job.camera.size)
    assert first is not None and last is not None
    if scene is None:
        scene, _ = render_scene(job)
    return _truth(job, first, last, poses, visible, ids, scene)


def _truth(job: SyntheticJob, first: Frame, last, poses, visible, ids, scene_frame: Frame) -> GroundTruth:
    script, fps, camera = job.script, job.fps, job.camera
    category = _category_of(job.cell)
    n = frame_count(script, fps)

    def frame_of(t: float) -> int:
        return min(round(t * fps), n - 1)

    picks = tuple(
        PickPlaceTruth(
            object_id=c.object_id,
            start_frame=frame_of(c.start),
            pick_frame=frame_of(c.pick),
            place_frame=frame_of(c.place),
            end_frame=frame_of(c.end),
            pick=(c.source.x, c.source.y, c.source.yaw),
            place=(c.target.x, c.target.y, c.target.yaw),
            container_id=c.container_id,
        )
        for c in script.carries
    )
    keys = [KeyFrame(0, "initial")]
    for c in script.carries:
        if c.pause is not None:
            keys.append(KeyFrame(frame_of(c.pause), "pause", c.object_id))
        keys.append(KeyFrame(frame_of(c.end), "after_place", c.object_id))
    keys.append(KeyFrame(n - 1, "final"))
    layout = script.layout
    return GroundTruth(
        task=job.task,
        video_type=video_type_of_task(job.task),
        seed=job.seed,
        lighting=job.lighting,
        nouns=layout.nouns,
        fps=fps,
        frame_count=n,
        width=camera.size[0],
        height=camera.size[1],
        demonstrator=script.demonstrator,
        demo_initial=scene_truth(layout.objects, first, camera, job.demo_renderer.look, category),
        demo_final=scene_truth(last[1], last[0], camera, job.demo_renderer.look, category),
        object_ids=ids,
        frame_poses=tuple(tuple(tuple(round(v, 5) for v in p) for p in f) for f in poses),
        hand_visible=tuple(visible),
        picks=picks,
        key_frames=tuple(keys),
        container_order=layout.container_order,
        scene_moved=job.moved,
        current_scene=scene_truth(job.scene_objects, scene_frame, camera, job.scene_renderer.look, category),
        goals=goals(layout, job.scene_objects),
    )


def write_job_folder(
    folder: Path, task: int, seed: int, lighting: str, cell: CellConfig, moved: bool | None = None
) -> GroundTruth:
    """Write one complete job folder: demo.mp4, scene_rgb.png, scene_depth.png, job.yaml
    (nouns for task 3; the synthetic options) and ground_truth.json. Returns the truth."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    job = make_job(task, seed, lighting, cell, moved)
    frame, depth = render_scene(job)
    truth = write_demo(job, folder / DEMO_FILE, frame)
    cv2.imwrite(str(folder / SCENE_RGB), cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(folder / SCENE_DEPTH), depth)
    spec: dict[str, object] = {"options": {"task": task, "seed": seed, "lighting": lighting}}
    if truth.nouns:
        spec["nouns"] = list(truth.nouns)
    (folder / JOB_YAML).write_text(yaml.safe_dump(spec, sort_keys=False))
    truth.save(folder / TRUTH_FILE)
    return truth
