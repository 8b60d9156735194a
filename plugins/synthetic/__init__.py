"""The synthetic cell: rendered demos and RGB-D scenes with full ground truth (issue 3).

Registers the ``synthetic`` demo and scene sources (the camera of the embedded simulated
cell) and the ``mlmd synth`` command. Heavy modules (OpenCV, the renderer) are imported
inside factories and commands so ``mlmd --help`` stays fast. The public entry point for
other tools is :func:`mlmd_plugins.synthetic.job.write_job_folder`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mlmd import hookimpl

TASK_NUMBERS = (1, 2, 3, 4, 5, 6)


def default_cell_path() -> Path:
    """The embedded simulated cell's config."""
    from mlmd.config import shipped_config

    return shipped_config()


def _scene_source(context):
    from .sources import SyntheticSceneSource

    return SyntheticSceneSource(context)


def _demo_source(context):
    from .sources import SyntheticDemoSource

    return SyntheticDemoSource(context)


@hookimpl
def register_demo_sources(register):
    register("synthetic", _demo_source)


@hookimpl
def register_scene_sources(register):
    register("synthetic", _scene_source)


# --------------------------------------------------------------------------- mlmd synth


def setup_synth(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``mlmd synth {videos,activity,detection,job,sheet}``."""
    parser.add_argument("--cell", type=Path, default=None, help="cell config (default: the simulated cell)")
    parser.add_argument(
        "--seed", type=int, default=0, help="dataset seed; the same seed gives the same files"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    sub = parser.add_subparsers(
        dest="synth_kind", required=True, metavar="{videos,activity,detection,job,sheet}"
    )
    videos = sub.add_parser("videos", help="demo videos, one folder per video type, with a CSV manifest")
    videos.add_argument("out", type=Path)
    videos.add_argument("--per-type", type=int, default=10, help="videos of each of the 5 types (9:1 split)")
    activity = sub.add_parser(
        "activity", help="unlabelled demos of random carries with their attributes, for pretraining"
    )
    activity.add_argument("out", type=Path)
    activity.add_argument("--count", type=int, default=100, help="demos to write")
    activity.add_argument(
        "--shard",
        default="0/1",
        metavar="I/N",
        help="write only the I-th of N equal shares (N processes share the work; default 0/1)",
    )
    detection = sub.add_parser("detection", help="RGB-D images with YOLO labels and a data.yaml")
    detection.add_argument("out", type=Path)
    detection.add_argument("--images", type=int, default=100)
    job = sub.add_parser("job", help="one complete job folder with its ground truth")
    job.add_argument("out", type=Path)
    job.add_argument("--task", type=int, choices=TASK_NUMBERS, required=True)
    job.add_argument("--lighting", choices=("bright", "dim"), default="bright")
    job.add_argument(
        "--moved", choices=("yes", "no", "random"), default="random", help="objects moved since the demo"
    )
    sheet = sub.add_parser("sheet", help="a contact sheet PNG of every class and video type, bright and dim")
    sheet.add_argument("out", type=Path, help="the PNG to write")


def run_synth(args: argparse.Namespace) -> int:
    import sys

    from mlmd.config import ConfigError, load_cell_config

    try:
        cell = load_cell_config(args.cell or default_cell_path())
    except ConfigError as exc:
        print(f"mlmd synth: {exc}", file=sys.stderr)
        return 2
    if args.synth_kind == "videos":
        from .dataset import write_videos

        if args.per_type < 1:
            print("mlmd synth videos: --per-type must be at least 1", file=sys.stderr)
            return 2
        rows = write_videos(args.out, args.per_type, args.seed, cell, progress=not args.quiet)
        print(f"{len(rows)} videos, manifest {args.out / 'videos' / 'manifest.csv'}")
    elif args.synth_kind == "activity":
        from .activity import write_activities

        try:
            index, shards = (int(v) for v in args.shard.split("/"))
            if args.count < 1 or not 0 <= index < shards:
                raise ValueError
        except ValueError:
            print("mlmd synth activity: expected --count >= 1, --shard I/N with 0 <= I < N", file=sys.stderr)
            return 2
        rows = write_activities(args.out, args.count, args.seed, cell, not args.quiet, (index, shards))
        print(f"{len(rows)} activity demos in {args.out / 'activity'}")
    elif args.synth_kind == "detection":
        from .dataset import write_detection

        if args.images < 1:
            print("mlmd synth detection: --images must be at least 1", file=sys.stderr)
            return 2
        data = write_detection(args.out, args.images, args.seed, cell, progress=not args.quiet)
        print(f"{args.images} images, dataset {data}")
    elif args.synth_kind == "sheet":
        from .sheet import write_contact_sheet

        print(f"contact sheet {write_contact_sheet(args.out, cell, args.seed)}")
    else:
        from .job import write_job_folder

        moved = {"yes": True, "no": False, "random": None}[args.moved]
        truth = write_job_folder(args.out, args.task, args.seed, args.lighting, cell, moved)
        print(f"task {truth.task} job in {args.out}: {truth.frame_count} frames at {truth.fps:g} fps")
    return 0


@hookimpl
def register_commands(register):
    register(
        ("synth",), "generate synthetic demos, scenes and datasets with ground truth", setup_synth, run_synth
    )
