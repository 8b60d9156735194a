"""The demo classifier: a TimeSformer trained here (the paper's VCM, issue 4).

Registers the ``vcm`` classifier and the ``mlmd train vcm`` and ``mlmd bench vcm``
commands. torch and OpenCV are imported inside factories and commands only, so that
``mlmd --help`` stays fast.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from mlmd import hookimpl


def _classifier(context):
    from .classifier import make_classifier

    return make_classifier(context)


@hookimpl
def register_classifiers(register):
    register("vcm", _classifier)


# --------------------------------------------------------------------------- mlmd train vcm


def setup_train(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``mlmd train vcm``."""
    from .classifier import NUMERIC_PRECISIONS

    parser.add_argument("data", type=Path, help="dataset: <data>/<video_type>/<name>.mp4 (+ manifest.csv)")
    parser.add_argument("--out", type=Path, required=True, help="run folder: checkpoints, metrics, vcm.pt")
    parser.add_argument("--per-type", type=int, default=None, help="use at most N videos of each type")
    parser.add_argument(
        "--include-test-rows",
        action="store_true",
        help="also train on rows the manifest marks 'test' (when the test set is another dataset)",
    )
    parser.add_argument("--val-fraction", type=float, default=0.2)
    parser.add_argument("--epochs", type=int, default=60)
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument(
        "--stem-lr-scale", type=float, default=1.0, help="the stem learns at this multiple of --lr"
    )
    parser.add_argument("--warmup-epochs", type=int, default=3)
    parser.add_argument("--patience", type=int, default=20, help="early stopping: epochs without improvement")
    parser.add_argument(
        "--precision",
        choices=NUMERIC_PRECISIONS,
        default="float32",
        help="bfloat16: train under bfloat16 autocast (1.5x as fast where the CPU has it natively)",
    )
    parser.add_argument("--frames", type=int, default=8)
    parser.add_argument(
        "--size", type=int, default=112, help="letterboxed frame side (a multiple of --patch)"
    )
    parser.add_argument(
        "--patch",
        type=int,
        default=16,
        help="token side in pixels, a power of two for a conv stem (224 at 32: 112's tokens, more detail)",
    )
    parser.add_argument("--dim", type=int, default=128)
    parser.add_argument("--depth", type=int, default=4)
    parser.add_argument("--heads", type=int, default=4)
    parser.add_argument("--dropout", type=float, default=0.0)
    parser.add_argument("--drop-path", type=float, default=0.05)
    parser.add_argument(
        "--motion",
        choices=("both", "ends", "previous", "none"),  # model.MOTION_KINDS, without importing torch
        default="both",
        help="difference channels: to the previous frame, to the clip's ends, both, or none",
    )
    parser.add_argument(
        "--stem",
        choices=("linear", "conv", "cnn"),  # model.STEMS
        default="conv",
        help="patch embedding: one projection, a narrow conv stack, or a wider CNN (hybrid)",
    )
    parser.add_argument(
        "--pool",
        choices=("cls", "cls+mean"),  # model.POOLS
        default="cls",
        help="what the head reads: the CLS token, or it plus the mean patch token",
    )
    parser.add_argument("--normalisation", choices=("clip", "fixed"), default="clip")
    parser.add_argument(
        "--photometric",
        choices=("strong", "mild"),  # dataset.PHOTOMETRIC
        default="strong",
        help="strength of the light augmentation (exposure, contrast, gamma, noise)",
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--cache", type=Path, default=None, help="clip cache folder (default: <out>/cache)")
    parser.add_argument("--restart", action="store_true", help="ignore an existing last.pt in --out")
    parser.add_argument(
        "--finish",
        action="store_true",
        help="end a stopped run now: calibrate and export its best checkpoint",
    )
    parser.add_argument(
        "--pretrain",
        action="store_true",
        help="<data> is an activity folder (mlmd synth activity): learn its attributes, export backbone.pt",
    )
    parser.add_argument(
        "--init", type=Path, default=None, help="start from this backbone.pt (a --pretrain run's)"
    )
    parser.add_argument(
        "--no-changes",
        action="store_true",
        help="the network alone: no head reading the demo's changes beside it",
    )
    parser.add_argument(
        "--place-scales",
        type=place_scales_arg,
        default=None,
        help="comma-separated sizes (px) the changes head reads START and END at (default 192; "
        "at 10 demos a type 256,320 classified 2 points more test demos right, session 17)",
    )
    parser.add_argument(
        "--head-members",
        type=positive_int,
        default=None,
        help="how many MLPs the changes head averages, each from its own seed (default 5; "
        "at 10 demos a type five were 0.1-0.6 points more accurate than one, session 18)",
    )
    parser.add_argument(
        "--cell",
        type=Path,
        default=None,
        help="also fit a head on the demos' objects, START and END read by this cell config's "
        "detector (the cell whose camera recorded them: for renders of "
        "plugins/vcm/weights/render_cell_320.yaml, that file)",
    )
    parser.add_argument(
        "--base",
        type=Path,
        default=None,
        help="train nothing but a changes head beside this vcm.pt's network (give its run's data, "
        "--per-type, --val-fraction and --seed, so that its validation videos are the same)",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def settings_from_args(args: argparse.Namespace, num_classes: int = 5):
    from .dataset import PHOTOMETRIC
    from .model import VcmConfig
    from .train import TrainSettings

    model = VcmConfig(
        num_classes=num_classes,
        frames=args.frames,
        image_size=args.size,
        patch=args.patch,
        dim=args.dim,
        depth=args.depth,
        heads=args.heads,
        dropout=args.dropout,
        drop_path=args.drop_path,
        motion=args.motion,
        stem=args.stem,
        pool=args.pool,
    )
    return TrainSettings(
        model=model,
        epochs=args.epochs,
        batch_size=args.batch_size,
        lr=args.lr,
        stem_lr_scale=args.stem_lr_scale,
        warmup_epochs=args.warmup_epochs,
        patience=args.patience,
        val_fraction=args.val_fraction,
        seed=args.seed,
        threads=args.threads,
        normalisation=args.normalisation,
        augment=PHOTOMETRIC[args.photometric],
        precision=args.precision,
        targets="activity" if args.pretrain else "video_type",
        init=str(args.init) if args.init else "",
        changes=not args.no_changes and not args.pretrain,
        place_scales=_place_scales(args),
        head_members=_head_members(args),
        objects_cell=str(args.cell or ""),
    )


def positive_int(text: str) -> int:
    """A whole number of at least 1."""
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a whole number of at least 1")
    return value


def _head_members(args: argparse.Namespace) -> int:
    from .changes import MEMBERS

    return args.head_members or MEMBERS


def place_scales_arg(text: str) -> tuple[int, ...]:
    """``--place-scales``: comma-separated whole pixel sizes, each checked."""
    from .changes import checked_scales

    try:
        return checked_scales(int(part) for part in text.split(","))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{text!r}: {exc}") from None


def _place_scales(args: argparse.Namespace) -> tuple[int, ...]:
    from .changes import PLACE_SCALES

    return args.place_scales or PLACE_SCALES


def training_items(
    data: Path, per_type: int | None, val_fraction: float, seed: int, include_test_rows: bool = False
):
    """The (train, validation) videos of a dataset: manifest ``test`` rows held out
    (unless ``include_test_rows``), optionally subsampled, then split by type and lighting."""
    from .dataset import scan, split, subsample

    items = [it for it in scan(data) if include_test_rows or it.split != "test"]
    if per_type is not None:
        items = subsample(items, per_type, seed)
    return split(items, val_fraction, seed)


def run_train(args: argparse.Namespace) -> int:
    from mlmd.components import StageError
    from mlmd.config import ConfigError

    from .train import add_changes_head, train

    heads = None
    try:
        command = "mlmd train vcm " + " ".join(shlex.quote(a) for a in sys.argv[3:] if a != "--finish")
        heads_flags = (
            ("--place-scales", args.place_scales),
            ("--head-members", args.head_members),
            ("--cell", args.cell),
        )
        for flag, given in heads_flags:
            if given and (args.pretrain or args.no_changes):
                raise ValueError(
                    f"{flag} sets the heads beside the network: --pretrain and --no-changes fit none"
                )
        if args.cell is not None:  # read before any training: a bad file is said at once
            from mlmd.config import load_cell_config

            load_cell_config(args.cell)
        if args.base is not None:
            if args.pretrain or args.no_changes:
                raise ValueError("--base adds a changes head; it cannot go with --pretrain or --no-changes")
            tr, val = training_items(
                args.data, args.per_type, args.val_fraction, args.seed, args.include_test_rows
            )
            _check_cell(args.cell, [*tr, *val])
            metrics = add_changes_head(
                args.base,
                tr,
                val,
                args.out,
                args.seed,
                args.threads,
                args.cache,
                command,
                not args.quiet,
                _place_scales(args),
                _head_members(args),
                str(args.cell or ""),
            )
            return _said(metrics, tr, val, args.out)
        if args.pretrain:
            from .pretraining import scan_activity, split_activity

            if args.per_type is not None:
                raise ValueError("--per-type counts video types; an activity folder has none (--pretrain)")
            items, heads = scan_activity(args.data)
            tr, val = split_activity(items, args.val_fraction, args.seed)
            settings = settings_from_args(args, sum(heads.values()))
        else:
            settings = settings_from_args(args)
            tr, val = training_items(
                args.data, args.per_type, args.val_fraction, args.seed, args.include_test_rows
            )
            _check_cell(args.cell, [*tr, *val])
        metrics = train(
            tr,
            val,
            settings,
            args.out,
            resume=not args.restart,
            progress=not args.quiet,
            command=command,
            cache_dir=args.cache,
            finish=args.finish,
            heads=heads,
        )
    except (StageError, ValueError, ConfigError) as exc:
        print(f"mlmd train vcm: {exc}", file=sys.stderr)
        return 2
    if heads:
        acc = metrics.get("validation", {}).get("accuracy", float("nan"))
        print(
            f"pretrained on {len(tr)} activity videos, validated on {len(val)}: mean attribute "
            f"accuracy {acc:.3f}; backbone {args.out / 'backbone.pt'}"
        )
        return 0
    return _said(metrics, tr, val, args.out)


def _check_cell(cell: Path | None, items) -> None:
    """With ``--cell``: every demo recorded by that cell's camera, said before any work."""
    if cell is not None:
        from .objects import check_recorded_by

        check_recorded_by(cell, [it.path for it in items])


def _said(metrics: dict, tr, val, out: Path) -> int:
    acc = metrics.get("validation", {}).get("accuracy", float("nan"))
    alone = metrics.get("validation_timesformer", {}).get("accuracy")
    network = "" if alone is None else f" (the network alone {alone:.3f})"
    # a head fitted on the validation videos too makes the fused figure not held out
    seen = " (the heads fitted on them too)" if "validation_note" in metrics else ""
    without = metrics.get("validation_without_objects", {}).get("accuracy")
    objects = "" if without is None else f" (without the demo's objects {without:.3f})"
    print(
        f"trained on {len(tr)} videos, validated on {len(val)}{seen}: accuracy {acc:.3f}{objects}{network}, "
        f"temperature {metrics['temperature']:.2f}; weights {out / 'vcm.pt'}"
    )
    return 0


# --------------------------------------------------------------------------- mlmd bench vcm


def _setup_bench(parser: argparse.ArgumentParser) -> None:
    from .bench import setup_bench

    setup_bench(parser)


def _run_bench(args: argparse.Namespace) -> int:
    from .bench import run_bench

    return run_bench(args)


@hookimpl
def register_commands(register):
    register(
        ("train", "vcm"), "train the demo classifier on a folder-per-class dataset", setup_train, run_train
    )
    register(
        ("bench", "vcm"),
        "accuracy, calibration, size and latency of the demo classifier",
        _setup_bench,
        _run_bench,
    )
