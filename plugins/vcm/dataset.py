"""Folder-per-class video datasets: scanning, splitting, clip caches and augmentation.

A dataset is ``<root>/<video_type>/<name>.mp4`` (also .avi, .mov, .mkv), where every
folder name is one of :data:`mlmd.model.VIDEO_TYPES`; that is what ``mlmd synth videos``
writes and what a user's own recordings need. An optional ``<root>/manifest.csv`` with a
``path`` column (relative to the root) may add ``lighting`` and ``split`` columns; rows
whose ``split`` is ``test`` are held out of training.

Training decodes each video once into a cache of ``4 x frames`` uniformly spaced frames,
letterboxed to the model's size, stored as uint8 ``.npy``; every epoch then samples and
augments from memory, which keeps a 2-core CPU busy with the network, not the decoder.
"""

from __future__ import annotations

import csv
import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mlmd.components import StageError
from mlmd.model import VIDEO_TYPES

from .video import pin_ends, probe, read_frames, sample_indices

VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm")
MANIFEST = "manifest.csv"
CACHE_FACTOR = 4  # cached frames per sampled frame: room for temporal jitter


@dataclass(frozen=True)
class VideoItem:
    """One labelled video of a dataset."""

    path: Path
    video_type: str
    lighting: str = "unknown"
    split: str = ""

    @property
    def label(self) -> int:
        return VIDEO_TYPES.index(self.video_type)


def scan(root: Path) -> list[VideoItem]:
    """Every video under ``root``'s class folders, with the manifest's extra columns."""
    root = Path(root)
    if not root.is_dir():
        raise StageError(f"{root}: dataset folder not found")
    extra = _manifest(root)
    items: list[VideoItem] = []
    for folder in sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")):
        videos = sorted(p for p in folder.iterdir() if p.suffix.lower() in VIDEO_SUFFIXES)
        if not videos:
            continue
        if folder.name not in VIDEO_TYPES:
            raise StageError(
                f"{folder}: folder name is not a video type; expected one of {', '.join(VIDEO_TYPES)}"
            )
        for v in videos:
            row = extra.get(v.relative_to(root).as_posix(), {})
            items.append(VideoItem(v, folder.name, row.get("lighting") or "unknown", row.get("split") or ""))
    if not items:
        raise StageError(f"{root}: no videos; expected <root>/<video_type>/<name>.mp4")
    return items


def _manifest(root: Path) -> dict[str, dict[str, str]]:
    path = root / MANIFEST
    if not path.is_file():
        return {}
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames is None or "path" not in reader.fieldnames:
            raise StageError(f"{path}: expected a CSV with a 'path' column, got {reader.fieldnames}")
        return {row["path"]: row for row in reader}


def subsample(items: Sequence[VideoItem], per_type: int, seed: int) -> list[VideoItem]:
    """At most ``per_type`` videos of each type, balanced over lighting conditions."""
    rng = np.random.default_rng(seed)
    out: list[VideoItem] = []
    for vt in VIDEO_TYPES:
        groups: dict[str, list[VideoItem]] = {}
        for it in items:
            if it.video_type == vt:
                groups.setdefault(it.lighting, []).append(it)
        for g in groups.values():
            rng.shuffle(g)
        # round-robin over lightings so 10 videos are 5 bright + 5 dim
        keys = sorted(groups)
        picked: list[VideoItem] = []
        while len(picked) < per_type and any(groups[k] for k in keys):
            for k in keys:
                if groups[k] and len(picked) < per_type:
                    picked.append(groups[k].pop())
        out.extend(picked)
    return out


def split(
    items: Sequence[VideoItem], val_fraction: float, seed: int
) -> tuple[list[VideoItem], list[VideoItem]]:
    """Stratified (type x lighting) train/validation split; at least one validation video
    per type that has two or more."""
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
    rng = np.random.default_rng(seed)
    train: list[VideoItem] = []
    val: list[VideoItem] = []
    for vt in VIDEO_TYPES:
        of_type = [it for it in items if it.video_type == vt]
        if not of_type:
            continue
        want = max(1, round(len(of_type) * val_fraction)) if len(of_type) >= 2 else 0
        by_light: dict[str, list[VideoItem]] = {}
        for it in of_type:
            by_light.setdefault(it.lighting, []).append(it)
        order: list[VideoItem] = []
        for g in by_light.values():
            rng.shuffle(g)
        # interleave lightings so the validation share covers each condition
        while any(by_light.values()):
            for k in sorted(by_light):
                if by_light[k]:
                    order.append(by_light[k].pop())
        val.extend(order[:want])
        train.extend(order[want:])
    return train, val


# --------------------------------------------------------------------------- cache


def cache_key(path: Path, frames: int, size: int) -> str:
    st = Path(path).stat()
    text = f"{Path(path).resolve()}|{st.st_size}|{st.st_mtime_ns}|{frames}|{size}"
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def cached_clip(path: Path, frames: int, size: int, cache_dir: Path) -> np.ndarray:
    """``frames`` uniformly spaced frames of a video (segment middles), letterboxed to
    ``size``; decoded once, then read from ``cache_dir``."""
    cache_dir.mkdir(parents=True, exist_ok=True)
    file = cache_dir / f"{cache_key(path, frames, size)}.npy"
    if file.is_file():
        try:
            return np.load(file)
        except (OSError, ValueError):
            file.unlink()  # a half-written cache entry from an interrupted run
    count, _ = probe(path)
    if count <= 0:
        raise StageError(f"{path}: reports no frames")
    clip = read_frames(path, sample_indices(count, frames), size)
    tmp = file.with_suffix(".tmp.npy")
    np.save(tmp, clip)
    tmp.replace(file)
    return clip


# --------------------------------------------------------------------------- augmentation


@dataclass(frozen=True)
class Augment:
    """Ranges of the training augmentations (all drawn per clip)."""

    temporal_crop: float = 0.05  # up to this fraction cut at each end
    speed: tuple[float, float] = (0.85, 1.18)  # time warp exponent: slower/faster starts
    crop_scale: tuple[float, float] = (0.9, 1.0)  # side of the random crop, of the frame
    flip: bool = True
    #: quarter turns too: the camera looks straight down, so a demo turned by 90 degrees is
    #: the same task done from another side of the table (eight views of every video)
    rotate: bool = True
    exposure: tuple[float, float] = (0.35, 1.2)  # overall level: a dim room
    contrast: tuple[float, float] = (0.6, 1.25)
    brightness: tuple[float, float] = (-0.08, 0.08)
    gamma: tuple[float, float] = (0.7, 1.5)
    gain: tuple[float, float] = (0.85, 1.15)  # per channel: white balance
    noise: tuple[float, float] = (0.0, 0.02)  # Gaussian sensor noise, of full scale


#: photometric strength presets of ``mlmd train vcm --photometric``; the geometric and
#: temporal augmentations are the same in both. ``mild`` keeps dim-light exposure down to
#: half (per-clip normalisation does the rest) and measured a little better on held-out
#: demos after 15 epochs (63% against 60%, 300 demos, 40 per type)
PHOTOMETRIC = {
    "strong": Augment(),
    "mild": Augment(exposure=(0.5, 1.1), contrast=(0.8, 1.15), gamma=(0.85, 1.25), noise=(0.0, 0.01)),
}


def eval_indices(cached: int, frames: int, ends: bool = False) -> np.ndarray:
    """The test-time frames (segment middles) within a cache of ``cached`` frames."""
    return sample_indices(cached, frames, ends=ends)


def train_indices(
    cached: int, frames: int, rng: np.random.Generator, aug: Augment, ends: bool = False
) -> np.ndarray:
    """Random frames within segments over a randomly cropped and time-warped span (with
    ``ends``, the first and last are the cache's: the crop and warp move the rest)."""
    a = rng.uniform(0.0, aug.temporal_crop)
    b = 1.0 - rng.uniform(0.0, aug.temporal_crop)
    u = (np.arange(frames) + rng.uniform(0.0, 1.0, frames)) / frames  # jittered segment positions
    u = u ** rng.uniform(*aug.speed)  # a demo done faster at the start or at the end
    pos = (a + (b - a) * u) * cached
    return pin_ends(np.clip(np.floor(pos), 0, cached - 1).astype(np.int64), cached, ends)


def augment_frames(clip: np.ndarray, rng: np.random.Generator, aug: Augment) -> np.ndarray:
    """Spatial and photometric augmentation of a uint8 (T, S, S, 3) clip, same size out."""
    t, s = clip.shape[0], clip.shape[1]
    side = max(8, round(s * rng.uniform(*aug.crop_scale)))
    y0, x0 = rng.integers(0, s - side + 1), rng.integers(0, s - side + 1)
    flip = aug.flip and rng.random() < 0.5
    turns = int(rng.integers(4)) if aug.rotate else 0
    out = np.empty_like(clip)
    for i in range(t):
        crop = clip[i, y0 : y0 + side, x0 : x0 + side]
        if side != s:
            crop = cv2.resize(crop, (s, s), interpolation=cv2.INTER_LINEAR)
        crop = np.rot90(crop, turns)
        out[i] = crop[:, ::-1] if flip else crop
    x = out.astype(np.float32) / 255.0
    x = x ** rng.uniform(*aug.gamma)
    x = x * rng.uniform(*aug.gain, size=3).astype(np.float32)
    mean = x.mean()
    level = mean * rng.uniform(*aug.exposure) + rng.uniform(*aug.brightness)
    x = (x - mean) * rng.uniform(*aug.contrast) * (level / max(mean, 1e-3)) + level
    sigma = rng.uniform(*aug.noise)
    if sigma > 0:
        x = x + rng.normal(0.0, sigma, x.shape).astype(np.float32)
    return (np.clip(x, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
