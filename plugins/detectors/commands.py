"""The command-line commands of the detectors plugin (argparse only at import time)."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path


def setup_train(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", type=Path, help="a YOLO-format data.yaml (mlmd synth detection writes one)")
    parser.add_argument("--out", type=Path, required=True, help="folder for checkpoints, metrics and best.pt")
    parser.add_argument("--epochs", type=int, default=60)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--size", type=int, default=320, help="network input size (images are letterboxed)")
    parser.add_argument("--crop", type=int, default=192, help="training window size; 0 for whole images")
    parser.add_argument("--width", type=int, default=24, help="channels of the first stage (model size)")
    parser.add_argument(
        "--head-width", type=int, default=None, help="channels of the heads (default: max(2 x width, 64))"
    )
    parser.add_argument("--lr", type=float, default=0.002)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--limit", type=int, default=None, help="use only the first N training images")
    parser.add_argument("--per-class", type=int, default=None, help="N images per class: limit = N x classes")
    parser.add_argument("--eval-every", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    parser.add_argument("--init", type=Path, default=None, help="start from these weights (a best.pt)")
    parser.add_argument("--paste", type=int, default=4, help="copy-paste: pieces per view (0: off)")
    parser.add_argument("--ema", type=float, default=0.995, help="weight averaging decay (0: off)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run_train(args: argparse.Namespace) -> int:
    from .learned.data import DatasetError
    from .learned.train import TrainConfig, train

    try:
        limit = _limit(args)
        cfg = TrainConfig(
            data=str(args.data),
            out=str(args.out),
            epochs=args.epochs,
            batch=args.batch,
            size=args.size,
            width=args.width,
            head_width=args.head_width,
            crop=args.crop or None,
            lr=args.lr,
            seed=args.seed,
            limit=limit,
            eval_every=args.eval_every,
            threads=args.threads,
            init=str(args.init) if args.init else None,
            paste=args.paste,
            ema=args.ema,
        )
        metrics = train(cfg, progress=not args.quiet, resume=args.resume)
    except DatasetError as exc:
        print(f"mlmd train detector: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({"weights": str(Path(args.out) / "best.pt"), **metrics}, indent=1))
    return 0


def _limit(args: argparse.Namespace) -> int | None:
    """The training images to use: ``--per-class`` N times the dataset's classes, else
    ``--limit``."""
    from .learned.data import read_spec

    return args.per_class * len(read_spec(args.data).names) if args.per_class else args.limit


def setup_refiner(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("data", type=Path, help="the YOLO-format data.yaml the detector was trained on")
    parser.add_argument("--detector", type=Path, required=True, help="the detector's best.pt")
    parser.add_argument("--out", type=Path, required=True, help="folder for best.pt (detector + refiner)")
    parser.add_argument(
        "--cell", type=Path, default=None, help="cell config of the camera, for the dataset's depth images"
    )
    parser.add_argument("--epochs", type=int, default=40)
    parser.add_argument("--width", type=int, default=16, help="channels of the first layer")
    parser.add_argument("--lr", type=float, default=0.003)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--limit", type=int, default=None, help="use only the first N training images")
    parser.add_argument("--per-class", type=int, default=None, help="N images per class: limit = N x classes")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--quiet", action="store_true", help="no progress lines")


def run_refiner(args: argparse.Namespace) -> int:
    from mlmd.config import ConfigError

    from .learned.data import DatasetError
    from .learned.refine import RefineConfig, train_refiner

    try:
        limit = _limit(args)
        cfg = RefineConfig(
            data=str(args.data),
            detector=str(args.detector),
            out=str(args.out),
            cell=str(args.cell) if args.cell else None,
            epochs=args.epochs,
            width=args.width,
            lr=args.lr,
            seed=args.seed,
            limit=limit,
            threads=args.threads,
        )
        if not args.detector.is_file():
            raise DatasetError(f"{args.detector}: no such detector weights file")
        metrics = train_refiner(cfg, progress=not args.quiet)
    except (DatasetError, ConfigError) as exc:
        print(f"mlmd train refiner: {exc}", file=sys.stderr)
        return 2
    print(json.dumps({"weights": str(Path(args.out) / "best.pt"), **metrics}, indent=1))
    return 0


def setup_bench(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "data", type=Path, help="a data.yaml of `mlmd synth detection` (depth and truth beside it)"
    )
    parser.add_argument("--cell", type=Path, default=None, help="cell config (default: the simulated cell)")
    parser.add_argument(
        "--weights",
        action="append",
        default=[],
        metavar="LABEL=PATH",
        help="learned weights to bench, e.g. n5=run5/best.pt (repeatable; default: every shipped file)",
    )
    parser.add_argument("--skip-opencv", action="store_true")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", type=Path, default=None, help="write the full report here")
    parser.add_argument("--note", default="", help="recorded in the report (how the set was made, ...)")


def run_bench(args: argparse.Namespace) -> int:
    import os
    import shlex

    # OpenMP workers that spin while they wait take the CPU from one another and from
    # everything else on a loaded machine (two threads on two busy cores measured 20x
    # slower than one); waiting passively costs little on an idle one. It must be set
    # before torch loads, so the report says whether it was in time.
    wait_policy_in_time = "torch" not in sys.modules
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

    import cv2
    import torch

    from mlmd.components import ComponentContext
    from mlmd.config import ConfigError, load_cell_config

    from .bench import YOLOV8N, bench_detector, check_targets, load_bench_set, machine, model_size, table
    from .learned.detector import SHIPPED, LearnedDetector
    from .opencv_detector import OpenCVDetector

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    cell_path = args.cell or Path(__file__).resolve().parents[2] / "cell_configs" / "sim_cell.yaml"
    weights = {}
    for spec in args.weights:
        label, sep, path = spec.partition("=")
        if not sep or not label or not path:
            print(f"mlmd bench detect: --weights expects LABEL=PATH, got {spec!r}", file=sys.stderr)
            return 2
        weights[label] = path
    weights = weights or _shipped(SHIPPED.parent)
    for path in (args.data, *weights.values()):
        if not Path(path).is_file():
            print(f"mlmd bench detect: no such file: {path}", file=sys.stderr)
            return 2
    try:
        cell = load_cell_config(cell_path)
    except ConfigError as exc:
        print(f"mlmd bench detect: {exc}", file=sys.stderr)
        return 2
    images = load_bench_set(args.data, cell)
    if not images:
        print(f"mlmd bench detect: {args.data}: no images under images/<split>/", file=sys.stderr)
        return 2
    names = cell.class_names()
    report: dict = {
        # the exact command line when run from the console script
        "command": shlex.join(["mlmd", *sys.argv[1:]]) if Path(sys.argv[0]).name == "mlmd" else None,
        "machine": machine(),
        "note": args.note,
        "data": str(args.data),
        "cell": str(cell_path),
        "images": len(images),
        "lighting": {c: sum(1 for i in images if i.lighting == c) for c in ("bright", "dim")},
        "threads": args.threads,
        "omp_wait_policy": os.environ["OMP_WAIT_POLICY"]
        if wait_policy_in_time
        else "unknown (torch loaded first)",
        "yolov8n": YOLOV8N,
        "detectors": {},
    }
    if not args.skip_opencv:
        d = OpenCVDetector(ComponentContext(cell, {}, Path("."), "opencv"))
        d.configure()
        entry = {
            "training_images": 0,
            "images_per_class": None,
            "note": "training-free (catalogue shape templates): the same result stands for 5 and 20 "
            "images per class",
            "params_m": 0.0,
            **bench_detector(d, images, names),
        }
        entry["targets"] = check_targets(entry, None)
        report["detectors"]["opencv"] = entry
    for label, path in weights.items():
        d = LearnedDetector(
            ComponentContext(cell, {"weights": path, "threads": args.threads}, Path("."), "learned")
        )
        d.configure()
        entry = {"weights": path, **model_size(Path(path)), **bench_detector(d, images, names)}
        entry["targets"] = check_targets(entry, entry["images_per_class"])
        report["detectors"][f"learned:{label}"] = entry
    if args.json:
        args.json.write_text(json.dumps(report, indent=1) + "\n")
    print(table(report))
    return 0


def _shipped(folder: Path) -> dict[str, str]:
    """Every weights file the manifest lists, by its stem (the default ``learned.pt`` first)."""
    manifest = folder / "manifest.json"
    names = list(json.loads(manifest.read_text())["weights"]) if manifest.is_file() else ["learned.pt"]
    names.sort(key=lambda n: (n != "learned.pt", n))
    return {Path(n).stem: str(folder / n) for n in names}


def register_all(register: Callable[..., None]) -> None:
    """Register every command of this plugin with ``register(path, help, setup, run)``."""
    register(
        ("train", "detector"),
        "train the learned object detector on a YOLO-format dataset",
        setup_train,
        run_train,
    )
    register(
        ("train", "refiner"),
        "train the learned detector's second look at each box (class from the box's own pixels and depth)",
        setup_refiner,
        run_refiner,
    )
    register(
        ("bench", "detect"),
        "benchmark the detectors: mAP, centre and height error, size, speed",
        setup_bench,
        run_bench,
    )
    from . import keyframe_bench

    register(
        ("bench", "keyframes"),
        "the detector on demo key frames (no depth) against synthetic ground truth",
        keyframe_bench.setup,
        keyframe_bench.run,
    )
