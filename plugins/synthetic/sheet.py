"""A contact sheet: every class and every video type, bright and dim, in one PNG.

So a person can judge the realism at a glance: row pairs of class crops (bright, dim)
and of demo frames mid-carry for each video type (bright, dim).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from mlmd.config import CellConfig
from mlmd.model import VIDEO_TYPES

from .camera import CameraModel
from .dataset import TASK_OF_TYPE
from .demo import hand_layers
from .job import make_job
from .render import LIGHTINGS, Renderer, sample_look
from .scene import CONTAINER_CLASSES, DRAGGED_CLASSES, new_object

TILE = 160


def _label(tile: np.ndarray, text: str) -> np.ndarray:
    out = tile.copy()
    cv2.putText(out, text, (4, TILE - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def _class_tile(cell: CellConfig, class_name: str, lighting: str, seed: int) -> np.ndarray:
    rng = np.random.default_rng(
        [seed, DRAGGED_CLASSES.index(class_name) if class_name in DRAGGED_CLASSES else 9]
    )
    camera = CameraModel.from_cell(cell)
    obj = new_object(rng, class_name, 0).moved(0.40, 0.0, float(rng.uniform(-0.5, 0.5)))
    frame = Renderer(camera, sample_look(rng, lighting), cell.table.height, cell.table).render([obj])
    half = 80 if obj.is_container else 40
    crop = frame.rgb[320 - half : 320 + half, 320 - half : 320 + half]
    return _label(cv2.resize(crop, (TILE, TILE), interpolation=cv2.INTER_AREA), f"{class_name} {lighting}")


def _video_tile(cell: CellConfig, video_type: str, lighting: str, seed: int) -> np.ndarray:
    job = make_job(TASK_OF_TYPE[video_type], seed, lighting, cell)
    carry = job.script.carries[0]
    objects, hand = job.script.objects_at((carry.pick + carry.place) / 2)
    layers = hand_layers(hand, job.script.demonstrator, job.demo_renderer.look, 0.45) if hand else []
    rgb = job.demo_renderer.render(objects, layers).rgb
    return _label(
        cv2.resize(rgb, (TILE, TILE), interpolation=cv2.INTER_AREA), f"{video_type[:18]} {lighting}"
    )


def write_contact_sheet(path: Path, cell: CellConfig, seed: int = 0) -> Path:
    """Write the sheet PNG to ``path``: 4 rows of class tiles, 2 rows of video tiles."""
    classes = DRAGGED_CLASSES + CONTAINER_CLASSES
    rows = []
    for lighting in LIGHTINGS:
        rows.append(np.hstack([_class_tile(cell, c, lighting, seed) for c in classes[:5]]))
        rows.append(np.hstack([_class_tile(cell, c, lighting, seed) for c in classes[5:]]))
    for lighting in LIGHTINGS:
        rows.append(np.hstack([_video_tile(cell, v, lighting, seed) for v in VIDEO_TYPES]))
    sheet = np.vstack(rows)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
    return path
