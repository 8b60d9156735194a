"""Datasets in the layouts users already know, written by ``mlmd synth``.

Videos (UCF101 style)::

    videos/<video_type>/<name>.mp4      one folder per class
    videos/<video_type>/<name>.json     the ground truth of that demo
    videos/manifest.csv                 one row per video: path, label, video_type, task, split, ...

Detection images (YOLO style)::

    detection/images/{train,test}/<name>.png   RGB
    detection/depth/{train,test}/<name>.png    16-bit depth in mm, same name
    detection/labels/{train,test}/<name>.txt   one "class xc yc w h" line per object, normalised
    detection/truth/{train,test}/<name>.json   poses, heights, boxes
    detection/data.yaml                        path, train, val, names

Seeds: a dataset's seed draws distinct sample seeds; one in ten goes to the test split,
so no test sample shares a seed with a training sample (paper 4.3's 9:1 split).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import yaml

from mlmd.config import CellConfig
from mlmd.model import VIDEO_TYPES

from .camera import CameraModel
from .job import job_rng, make_job, scene_truth, write_demo
from .render import LIGHTINGS, Renderer, sample_look, sensor_depth
from .scene import CONTAINER_CLASSES, DRAGGED_CLASSES, PlacedObject, Placer, new_object, place_inside

#: The task each video type is demonstrated with when writing a video set.
TASK_OF_TYPE = {
    "simple_manipulation": 1,
    "rearrange": 2,
    "follow_motion": 4,
    "same_shape": 5,
    "pick_in_order_restore": 6,
}
MANIFEST_FIELDS = (
    "path",
    "label",
    "video_type",
    "task",
    "split",
    "seed",
    "lighting",
    "fps",
    "frames",
    "duration_s",
)


class Progress:
    """A plain progress bar on stderr: ``label [#####.....] 12/40 3.1 s``."""

    def __init__(self, total: int, label: str, stream=None, enabled: bool = True) -> None:
        self.total, self.label, self.done = total, label, 0
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.start = time.monotonic()

    def step(self) -> None:
        self.done += 1
        if not self.enabled:
            return
        width = 30
        filled = int(width * self.done / max(self.total, 1))
        elapsed = time.monotonic() - self.start
        bar = "#" * filled + "." * (width - filled)
        self.stream.write(f"\r{self.label} [{bar}] {self.done}/{self.total} {elapsed:.1f} s")
        if self.done >= self.total:
            self.stream.write("\n")
        self.stream.flush()


def split_seeds(seed: int, n: int) -> tuple[list[int], list[int]]:
    """``n`` distinct sample seeds drawn from ``seed``: (train, test), test being one in ten."""
    seeds = [int(s) for s in np.random.default_rng(seed).choice(2**31 - 1, size=n, replace=False)]
    n_test = max(1, round(n / 10)) if n >= 2 else 0
    return seeds[n_test:], seeds[:n_test]


def dataset_samples(seed: int, n: int) -> Iterator[tuple[str, int, str]]:
    """(split, sample seed, lighting) for n samples, bright and dim alternating in each split."""
    train, test = split_seeds(seed, n)
    for split, seeds in (("train", train), ("test", test)):
        for i, s in enumerate(seeds):
            yield split, s, LIGHTINGS[i % 2]


# --------------------------------------------------------------------------- videos


def write_videos(
    out: Path,
    per_type: int,
    seed: int,
    cell: CellConfig,
    progress: bool = True,
    types: tuple[str, ...] = VIDEO_TYPES,
) -> list[dict[str, object]]:
    """Write ``per_type`` demo videos of each video type in ``types`` (all five by
    default); return the manifest rows. Labels are indices into mlmd.model.VIDEO_TYPES."""
    root = Path(out) / "videos"
    rows: list[dict[str, object]] = []
    bar = Progress(per_type * len(types), "videos", enabled=progress)
    for video_type in types:
        label = VIDEO_TYPES.index(video_type)
        folder = root / video_type
        folder.mkdir(parents=True, exist_ok=True)
        task = TASK_OF_TYPE[video_type]
        for split, s, lighting in dataset_samples(seed * 31 + label, per_type):
            name = f"{video_type}_{s:010d}_{lighting}"
            job = make_job(task, s, lighting, cell)
            truth = write_demo(job, folder / f"{name}.mp4")
            truth.save(folder / f"{name}.json")
            rows.append(
                {
                    "path": f"{video_type}/{name}.mp4",
                    "label": label,
                    "video_type": video_type,
                    "task": task,
                    "split": split,
                    "seed": s,
                    "lighting": lighting,
                    "fps": truth.fps,
                    "frames": truth.frame_count,
                    "duration_s": round(truth.duration_s, 3),
                }
            )
            bar.step()
    with (root / "manifest.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=MANIFEST_FIELDS)
        writer.writeheader()
        writer.writerows(rows)
    return rows


# --------------------------------------------------------------------------- detection


def random_scene(rng: np.random.Generator) -> tuple[PlacedObject, ...]:
    """A cluttered scene for detection: 0-2 containers, 2-7 objects, some inside containers."""
    placer = Placer(rng)
    objects: list[PlacedObject] = []
    for _ in range(int(rng.integers(0, 3))):
        try:
            objects.append(placer.place(new_object(rng, str(rng.choice(CONTAINER_CLASSES)), len(objects))))
        except RuntimeError:
            break
    containers = list(objects)
    for _ in range(int(rng.integers(2, 8))):
        obj = new_object(rng, str(rng.choice(DRAGGED_CLASSES)), len(objects))
        try:
            if containers and rng.random() < 0.3:
                host = containers[int(rng.integers(len(containers)))]
                inside_already = [
                    o for o in objects if o.z > 0 and abs(o.x - host.x) < 0.06 and abs(o.y - host.y) < 0.06
                ]
                objects.append(place_inside(rng, obj, host, inside_already))
            else:
                objects.append(placer.place(obj, max_tries=300))
        except RuntimeError:
            continue
    return tuple(objects)


def yolo_lines(
    truth_objects, class_names: tuple[str, ...], width: int, height: int, min_pixels: int = 4
) -> list[str]:
    """YOLO label lines ``class xc yc w h`` (normalised) for the visible objects."""
    lines = []
    for o in truth_objects:
        if o.box is None or o.class_name not in class_names:
            continue
        x1, y1, x2, y2 = o.box
        if (x2 - x1) < min_pixels or (y2 - y1) < min_pixels:
            continue
        xc, yc = (x1 + x2) / 2 / width, (y1 + y2) / 2 / height
        w, h = (x2 - x1) / width, (y2 - y1) / height
        lines.append(f"{class_names.index(o.class_name)} {xc:.6f} {yc:.6f} {w:.6f} {h:.6f}")
    return lines


def write_detection(out: Path, n_images: int, seed: int, cell: CellConfig, progress: bool = True) -> Path:
    """Write ``n_images`` RGB-D detection images with YOLO labels; return the data.yaml path."""
    root = Path(out) / "detection"
    names = cell.class_names()
    camera = CameraModel.from_cell(cell)
    category = {n: str(c.value) for n, c in cell.classes.items()}
    bar = Progress(n_images, "detection", enabled=progress)
    for split, s, lighting in dataset_samples(seed, n_images):
        rng = job_rng(0, s, lighting)
        objects = random_scene(rng)
        look = sample_look(rng, lighting)
        frame = Renderer(camera, look, cell.table.height, cell.table).render(objects)
        truth = scene_truth(objects, frame, camera, look, lambda n: category.get(n, "dragged"))
        name = f"{s:010d}_{lighting}"
        for sub in ("images", "depth", "labels", "truth"):
            (root / sub / split).mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(root / "images" / split / f"{name}.png"), cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(root / "depth" / split / f"{name}.png"), sensor_depth(frame.depth, rng))
        lines = yolo_lines(truth.objects, names, *camera.size)
        (root / "labels" / split / f"{name}.txt").write_text("".join(line + "\n" for line in lines))
        (root / "truth" / split / f"{name}.json").write_text(json.dumps(dataclasses.asdict(truth), indent=1))
        bar.step()
    data = {
        "path": str(root.resolve()),
        "train": "images/train",
        "val": "images/test",
        "test": "images/test",
        "names": dict(enumerate(names)),
    }
    (root / "data.yaml").write_text(yaml.safe_dump(data, sort_keys=False))
    return root / "data.yaml"
