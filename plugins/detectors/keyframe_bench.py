"""``mlmd bench keyframes``: the cell's detector on demo key frames, against ground truth.

Demo frames carry no depth, so the detector reads them by colour alone, and what it misses
there the task templates cannot read (a part missed in a pause breaks a task-6 demo). This
bench takes synthetic job folders (those ``mlmd bench tasks`` renders into its cache: a
``demo.mp4`` and its ``ground_truth.json``), finds each demo's key frames as a job does
(:func:`mlmd.keyframes.find_key_frames`), detects each as a job does (no depth, the cell
camera) and compares the objects with the true poses at that frame: a true object is
found when a detection of its class lies within :data:`MATCH_M` on the table; a detection
of another class there is a wrong class; a detection near no true object is extra.
Frames where the demonstrator's hand is in view are reported apart: the hand hides and
holds parts there, and the templates read the other frames.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

#: a detection this close (m, on the table) to a true object is that object
MATCH_M = 0.025
#: a progress line after this many demos
PROGRESS_EVERY = 50


@dataclass(frozen=True)
class FrameResult:
    """One key frame of one demo: what the detector found against the truth."""

    job: str
    lighting: str
    kind: str
    index: int
    hand: bool
    objects: int
    missed: tuple[str, ...]
    wrong: tuple[tuple[str, str], ...]  # (true class, detected class)
    extra: tuple[str, ...]
    seconds: float

    @property
    def right(self) -> bool:
        return not (self.missed or self.wrong or self.extra)


def score(
    found: Sequence[tuple[str, np.ndarray]], truth: Sequence[tuple[str, np.ndarray]], radius: float = MATCH_M
) -> tuple[tuple[str, ...], tuple[tuple[str, str], ...], tuple[str, ...]]:
    """(missed, wrong, extra) of detections ``found`` against true objects ``truth``, each a
    (class, xy) pair: every true object takes the nearest unused detection of its class
    within ``radius``, else the nearest unused one of any class there (a wrong class)."""
    used: set[int] = set()
    missed: list[str] = []
    wrong: list[tuple[str, str]] = []
    for cls, xy in truth:
        distances = (
            (float(np.linalg.norm(f_xy - xy)), j) for j, (_, f_xy) in enumerate(found) if j not in used
        )
        near = [j for d, j in sorted(distances) if d < radius]
        same = [j for j in near if found[j][0] == cls]
        if same:
            used.add(same[0])
        elif near:
            used.add(near[0])
            wrong.append((cls, found[near[0]][0]))
        else:
            missed.append(cls)
    extra = tuple(found[j][0] for j in range(len(found)) if j not in used)
    return tuple(missed), tuple(wrong), extra


def bench_job(folder: Path, detector, intrinsics, camera_pose) -> list[FrameResult]:
    """Every key frame of the job in ``folder``, detected and scored."""
    from mlmd_plugins.synthetic.truth import GroundTruth

    from mlmd.keyframes import find_key_frames
    from mlmd.model import SceneCapture

    truth = GroundTruth.load(folder / "ground_truth.json")
    classes = {o.id: o.class_name for o in truth.demo_initial.objects}
    no_depth = np.zeros((intrinsics.height, intrinsics.width), np.uint16)
    results = []
    for frame in find_key_frames(folder / "demo.mp4"):
        began = time.perf_counter()
        scene = detector.detect(SceneCapture(frame.rgb, no_depth, intrinsics, camera_pose, 0.0))
        seconds = time.perf_counter() - began
        poses = truth.frame_poses[frame.index]
        true = [(classes[oid], np.asarray(poses[j][:2])) for j, oid in enumerate(truth.object_ids)]
        found = [(o.class_name, np.asarray(o.position[:2])) for o in scene.objects]
        missed, wrong, extra = score(found, true)
        results.append(
            FrameResult(
                "/".join(folder.parts[-3:]),
                truth.lighting,
                str(frame.kind),
                frame.index,
                bool(truth.hand_visible[frame.index]),
                len(true),
                missed,
                wrong,
                extra,
                seconds,
            )
        )
    return results


def warm_up(detector, intrinsics, camera_pose) -> None:
    """One untimed detection of a bare grey table, so no frame's time holds the set-up."""
    from mlmd.model import SceneCapture

    grey = np.full((intrinsics.height, intrinsics.width, 3), 128, np.uint8)
    no_depth = np.zeros(grey.shape[:2], np.uint16)
    detector.detect(SceneCapture(grey, no_depth, intrinsics, camera_pose, 0.0))


def summarise(results: Iterable[FrameResult]) -> dict:
    """Counts per lighting and kind of view (``hand``: a frame with the hand in view)."""
    groups: dict[str, list[FrameResult]] = {}
    for r in results:
        view = "hand" if r.hand else r.kind
        groups.setdefault(f"{r.lighting}/{view}", []).append(r)
    summary = {}
    for key in sorted(groups):
        rs = groups[key]
        objects = sum(r.objects for r in rs)
        summary[key] = {
            "frames": len(rs),
            "frames_right": sum(r.right for r in rs),
            "objects": objects,
            "missed": sum(len(r.missed) for r in rs),
            "wrong_class": sum(len(r.wrong) for r in rs),
            "extra": sum(len(r.extra) for r in rs),
            "found_pct": round(100.0 * (objects - sum(len(r.missed) for r in rs)) / max(objects, 1), 2),
            "median_ms": round(1000.0 * statistics.median(r.seconds for r in rs), 1),
        }
    return summary


def table(summary: dict) -> str:
    head = "| lighting/view | frames | all right | objects | missed | wrong class | extra | ms/frame |"
    lines = [head, "|---|---|---|---|---|---|---|---|"]
    for key, s in summary.items():
        lines.append(
            f"| {key} | {s['frames']} | {s['frames_right']} | {s['objects']} | {s['missed']} | "
            f"{s['wrong_class']} | {s['extra']} | {s['median_ms']} |"
        )
    return "\n".join(lines)


def job_folders(roots: Sequence[Path]) -> list[Path]:
    """The job folders under ``roots`` (each itself, or any depth below): those with a
    demo and its ground truth."""
    found = {p.parent for root in roots for p in Path(root).rglob("ground_truth.json")}
    return sorted(f for f in found if (f / "demo.mp4").is_file())


def setup(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "jobs",
        type=Path,
        nargs="+",
        help="synthetic job folders or folders of them (the jobs/ of a bench tasks --out)",
    )
    parser.add_argument("--cell", type=Path, default=None, help="cell config (default: the simulated cell)")
    parser.add_argument("--limit", type=int, default=None, help="only the first N job folders")
    parser.add_argument("--json", type=Path, default=None, help="write the summary and every frame here")
    parser.add_argument("--quiet", action="store_true", help="no progress lines")
    parser.add_argument(
        "--list", action="store_true", help="print every frame without the hand that is not right"
    )


def run(args: argparse.Namespace) -> int:
    from mlmd.config import ConfigError, load_cell_config, shipped_config
    from mlmd.plugins import Plugins

    folders = job_folders(args.jobs)[: args.limit]
    if not folders:
        roots = ", ".join(str(j) for j in args.jobs)
        print(f"{roots}: no job folders (a demo.mp4 beside a ground_truth.json) under it")
        return 2
    try:
        cell = load_cell_config(args.cell or shipped_config())
        with tempfile.TemporaryDirectory() as data:
            detector = Plugins.for_cell(cell).build(cell, "detector", Path(data))
            getattr(detector, "activate", lambda: None)()
            k, pose = cell.camera.intrinsics.intrinsics(), cell.camera.pose.pose()
            warm_up(detector, k, pose)
            results = []
            for n, folder in enumerate(folders, start=1):
                results += bench_job(folder, detector, k, pose)
                if not args.quiet and (n % PROGRESS_EVERY == 0 or n == len(folders)):
                    print(f"{n}/{len(folders)} demos, {len(results)} key frames", flush=True)
    except ConfigError as exc:
        print(exc)
        return 2
    import cv2

    from mlmd.host import machine_facts

    machine = machine_facts(opencv=cv2.__version__, numpy=np.__version__)
    summary = summarise(results)
    print(f"{len(folders)} demos, {len(results)} key frames, detector {cell.stages.detector.use!r}")
    print(f"machine: {machine['cpu']}, {machine['cores']} cores, load {machine['load_average'][0]:.1f}")
    print(table(summary))
    wrong = [r for r in results if not r.hand and not r.right]
    if args.list:
        for r in wrong:
            print(
                f"{r.job} frame {r.index} ({r.kind}): missed {list(r.missed)}, "
                f"wrong {list(r.wrong)}, extra {list(r.extra)}"
            )
    if args.json:
        report = {
            "jobs": [str(j) for j in args.jobs],
            "detector": cell.stages.detector.use,
            "machine": machine,
            "summary": summary,
            "frames": [asdict(r) for r in results],
        }
        args.json.write_text(json.dumps(report, indent=1) + "\n")
    return 0
