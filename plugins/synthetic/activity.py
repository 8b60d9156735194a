"""Random cell activity: demos of no task, for pretraining the demo classifier.

An activity is what a person might do at the cell: one to four carries of the objects on
the table, each to a free spot or into a container, the same object again or another,
letting go and stepping back or not. The six tasks' demos are special cases of it, but
an activity is drawn without any of them in mind and carries no video type.

What the simulator knows about an activity comes with it as its *attributes*: how many
carries, how many objects moved, how many carries ended in a container, whether the hand
paused, whether the moved objects share a shape, whether the last carry returned an
object to the container it started in. ``mlmd train vcm --pretrain`` learns to read these
from the video; a classifier fine-tuned from that backbone then needs fewer labelled
demos (the paper's TimeSformer starts from Kinetics for the same reason).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np

from mlmd.config import CellConfig

from .camera import CameraModel
from .dataset import Progress, dataset_samples
from .demo import FPS_CHOICES, plan_demo, render_demo
from .hand import sample_demonstrator
from .job import job_rng, write_video
from .layouts import TaskLayout, Transfer
from .render import Renderer, sample_look
from .scene import CONTAINER_CLASSES, DRAGGED_CLASSES, PlacedObject, Placer, new_object, place_inside

#: Each attribute and its number of classes (values 0 .. n-1; counts are stored minus one
#: where they cannot be zero).
ATTRIBUTES: dict[str, int] = {
    "carries": 4,  # 1-4 carries, stored 0-3
    "objects_moved": 4,  # 1-4 distinct objects, stored 0-3
    "into_containers": 5,  # 0-4 carries that ended in a container
    "pauses": 2,  # the hand let go and stepped back after each carry
    "same_class": 2,  # every moved object is of one class
    "returns": 2,  # the last carry put an object back in the container it started in
}
ATTRIBUTES_FILE = "attributes.json"  # what the classifier's pretraining reads the heads from
ACTIVITY_TASK = 0  # the job-RNG stream of activities: no task uses 0
MANIFEST_FIELDS = ("path", "seed", "lighting", "fps", "frames", *ATTRIBUTES)


def random_activity(rng: np.random.Generator) -> tuple[TaskLayout, dict[str, int]]:
    """A random layout and carries, and its attributes. Draws again when the table gets
    too crowded for a draw to fit."""
    for _ in range(50):
        try:
            return _draw(rng)
        except RuntimeError:
            continue
    raise RuntimeError("could not lay out an activity")


def _draw(rng: np.random.Generator) -> tuple[TaskLayout, dict[str, int]]:
    placer = Placer(rng)
    objects: list[PlacedObject] = []
    for _ in range(int(rng.integers(0, 4))):
        objects.append(placer.place(new_object(rng, str(rng.choice(CONTAINER_CLASSES)), len(objects)), 4000))
    containers = list(objects)
    n_objects = int(rng.integers(1, 6))
    if rng.random() < 0.35:  # several of one shape, as in a sorting job
        classes = [str(rng.choice(DRAGGED_CLASSES))] * n_objects
    else:
        classes = [str(c) for c in rng.choice(DRAGGED_CLASSES, size=n_objects, replace=False)]
    inside: dict[int, list[PlacedObject]] = {c.id: [] for c in containers}
    home: dict[int, int | None] = {}
    for c in classes:
        obj = new_object(rng, c, len(objects))
        if containers and rng.random() < 0.3:
            host = containers[int(rng.integers(len(containers)))]
            obj = place_inside(rng, obj, host, inside[host.id])
            inside[host.id].append(obj)
            home[obj.id] = host.id
        else:
            obj = placer.place(obj, 2000)
            home[obj.id] = None
        objects.append(obj)
    dragged = [o for o in objects if not o.is_container]
    where = {o.id: o for o in dragged}
    at: dict[int, int | None] = dict(home)
    pause = bool(rng.random() < 0.4)
    transfers: list[Transfer] = []
    previous: int | None = None
    n_carries = int(rng.integers(1, 5))
    for k in range(n_carries):
        ident = _next_object(rng, dragged, previous, {t.object_id for t in transfers})
        obj = where[ident]
        if at[ident] is not None:
            inside[at[ident]] = [o for o in inside[at[ident]] if o.id != ident]
        hosts = [c for c in containers if c.id != at[ident]]
        going_home = home[ident] is not None and home[ident] != at[ident]
        if k == n_carries - 1 and going_home and rng.random() < 0.5:
            host = next(c for c in containers if c.id == home[ident])  # put it back
        elif hosts and rng.random() < 0.5:
            host = hosts[int(rng.integers(len(hosts)))]
        else:
            host = None
        if host is not None:
            target = place_inside(rng, obj, host, inside[host.id])
            inside[host.id].append(target)
            at[ident] = host.id
        else:
            target = placer.spot(obj)
            at[ident] = None
        transfers.append(Transfer(ident, target, at[ident], pause))
        where[ident] = target
        previous = ident
    moved = {t.object_id for t in transfers}
    last = transfers[-1]
    attributes = {
        "carries": len(transfers) - 1,
        "objects_moved": len(moved) - 1,
        "into_containers": sum(t.container_id is not None for t in transfers),
        "pauses": int(pause),
        "same_class": int(len({where[i].class_name for i in moved}) == 1),
        "returns": int(last.container_id is not None and last.container_id == home[last.object_id]),
    }
    return TaskLayout(ACTIVITY_TASK, tuple(objects), tuple(transfers)), attributes


def _next_object(
    rng: np.random.Generator, dragged: list[PlacedObject], previous: int | None, moved: set[int]
) -> int:
    """The object of the next carry: a third of the time the one just carried; otherwise mostly
    one not yet moved, so that carries of several objects are as common as of one."""
    if previous is not None and (len(dragged) == 1 or rng.random() < 0.35):
        return previous
    others = [o.id for o in dragged if o.id != previous]
    fresh = [i for i in others if i not in moved]
    pool = fresh if fresh and rng.random() < 0.8 else others
    return int(rng.choice(pool))


def write_activity_demo(path: Path, seed: int, lighting: str, cell: CellConfig) -> dict[str, object]:
    """Render one activity demo to ``path`` (mp4); return its manifest row (less its path)."""
    rng = job_rng(ACTIVITY_TASK, seed, lighting)
    camera = CameraModel.from_cell(cell)
    layout, attributes = random_activity(rng)
    who = sample_demonstrator(rng, (float(camera.centre[0]), float(camera.centre[1])))
    renderer = Renderer(camera, sample_look(rng, lighting), cell.table.height, cell.table)
    script = plan_demo(layout, rng, who)
    fps = float(rng.choice(FPS_CHOICES))
    frames = [frame.rgb for frame, _ in render_demo(script, renderer, fps)]
    write_video(path, frames, fps, camera.size)
    return {"seed": seed, "lighting": lighting, "fps": fps, "frames": len(frames), **attributes}


def write_activities(
    out: Path, count: int, seed: int, cell: CellConfig, progress: bool = True, shard: tuple[int, int] = (0, 1)
) -> list[dict[str, object]]:
    """Write ``count`` activity demos to ``out/activity/`` with ``manifest.csv``; return
    the rows. ``shard`` (i, n) writes only every n-th demo from the i-th, to a manifest of
    its own (``manifest_i.csv``): n processes share the work, and the loader reads all."""
    index, shards = shard
    if not 0 <= index < shards:
        raise ValueError(f"shard: expected 0 <= index < count, got {index} of {shards}")
    root = Path(out) / "activity"
    root.mkdir(parents=True, exist_ok=True)
    (root / ATTRIBUTES_FILE).write_text(json.dumps(ATTRIBUTES, indent=1))
    samples = [s for i, s in enumerate(dataset_samples(seed, count)) if i % shards == index]
    bar = Progress(len(samples), "activity", enabled=progress)
    rows = []
    for _split, s, lighting in samples:
        name = f"activity_{s:010d}_{lighting}.mp4"
        rows.append({"path": name, **write_activity_demo(root / name, s, lighting, cell)})
        bar.step()
    manifest = root / ("manifest.csv" if shards == 1 else f"manifest_{index}.csv")
    with manifest.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=MANIFEST_FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    return rows
