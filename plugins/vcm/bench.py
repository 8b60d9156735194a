"""``mlmd bench vcm``: accuracy, calibration, size and latency of the demo classifier.

Two training regimes as in paper 4.4: 10 videos per type (MLM(S)) and 40 per type
(MLM(N)), each trained here from scratch unless weights are given, then tested on a
held-out folder-per-class set (every video of it, bright and dim reported apart).
Latency is decode plus inference of one ~5 s demo, the median of ``--runs`` runs after
warm-up, on ``--threads`` threads; for weights with a changes head (:mod:`.changes`) the
decode part is the whole demo's, at 10 samples a second, and the reading of its changes.
With ``--cell`` and weights with an objects head (:mod:`.objects`), the demo's START and
END are detected by that cell's detector as a job detects them, on another thread beside
the network; the latency includes the wait for them where the classifier is unsure
without them (its ``read_objects_below``), and the report says whether it waited.
torch is imported inside the functions so that building the CLI stays fast.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import ExitStack
from functools import partial
from pathlib import Path

PAPER = {"parameters": 121.4e6, "flops": 590e9, "latency_ms": [352.2, 643.4], "gpu": "NVIDIA 3060Ti"}
REGIMES = {"S": 10, "N": 40}
#: confidence thresholds the report tables, for choosing the cell's jobs.min_task_confidence
SWEEP = (0.5, 0.6, 0.7, 0.8, 0.9)


def setup_bench(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``mlmd bench vcm``."""
    from .classifier import PRECISIONS

    parser.add_argument("--test", type=Path, required=True, help="held-out folder-per-class test set")
    parser.add_argument("--train", type=Path, default=None, help="training set to train the regimes from")
    parser.add_argument(
        "--out", type=Path, default=Path("vcm_bench"), help="run folders of the trained regimes"
    )
    parser.add_argument("--weights-s", type=Path, default=None, help="use these weights for 10 per type")
    parser.add_argument("--weights-n", type=Path, default=None, help="use these weights for 40 per type")
    parser.add_argument("--regimes", default="S,N", help="which regimes: S, N or S,N")
    parser.add_argument("--epochs", type=int, default=60)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--runs", type=int, default=20, help="latency runs after warm-up")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--views", type=int, choices=(1, 2, 4, 8), default=1, help="test-time views (classifier 'views')"
    )
    parser.add_argument(
        "--precision",
        choices=PRECISIONS,
        default="auto",
        help="the classifier's stem precision (classifier 'precision'; auto: bfloat16 where native)",
    )
    parser.add_argument(
        "--latency-video", type=Path, default=None, help="default: the test video nearest 5 s"
    )
    parser.add_argument(
        "--threshold", type=float, default=0.6, help="the cell's jobs.min_task_confidence, for the hold rate"
    )
    parser.add_argument(
        "--cell",
        type=Path,
        default=None,
        help="read the demos' objects with this cell config's detector, as a job does, for weights "
        "with an objects head (the cell whose camera recorded the test set: for renders of "
        "plugins/vcm/weights/render_cell_320.yaml, that file); without it they are classified "
        "without their objects",
    )
    parser.add_argument("--json", type=Path, default=None, help="write the report here")
    parser.add_argument("--quiet", action="store_true")


def machine() -> dict:
    """What the numbers were measured on."""
    import torch

    from mlmd.host import machine_facts

    return machine_facts(torch=torch.__version__)


def evaluate(classifier, items, progress: bool = True, threshold: float = 0.6, reader=None) -> dict:
    """Classify every test video through the deployed path (decode + inference); with an
    :class:`.objects.ObjectReader`, its START and END detected as a job detects them."""
    import numpy as np
    import torch

    from mlmd.model import VIDEO_TYPES

    from .train import evaluation

    logits_like, labels, lighting, rates, read = _classified(classifier, items, progress, reader)
    res = evaluation(torch.tensor(logits_like), np.array(labels), 1.0, lighting)
    for cond in sorted(set(lighting)):
        m = np.array(lighting) == cond
        pred = np.array(logits_like).argmax(1)
        from .report import per_class_recall

        res[f"recall_{cond}"] = per_class_recall(np.array(labels)[m], pred[m], VIDEO_TYPES)
        res[f"videos_{cond}"] = int(m.sum())
    # what the runner does with these labels: below the threshold the job waits for the operator
    probs = np.exp(np.array(logits_like))
    conf, pred = probs.max(1), probs.argmax(1)
    sure = conf >= threshold
    right = pred == np.array(labels)
    res["by_frame_rate"] = by_frame_rate(rates, right)
    res["threshold"] = threshold
    res["held_for_operator"] = float((~sure).mean())
    res["not_held_accuracy"] = float(right[sure].mean()) if sure.any() else None
    res["wrong_and_not_held"] = float((sure & ~right).mean())
    res["threshold_sweep"] = threshold_sweep(conf, right)
    # where the classifier was unsure without them (None: the objects were not offered)
    res["objects_read_share"] = None if reader is None else read / max(len(items), 1)
    # ECE and NLL here are of the calibrated probabilities (the *_calibrated keys repeat them)
    return res


def _classified(classifier, items, progress: bool, reader) -> tuple[list, list, list, list, int]:
    """(log-probabilities, labels, lighting, frame rates) of the test videos, and of how
    many the classifier read the objects."""
    import numpy as np

    from mlmd.model import VIDEO_TYPES

    from .video import probe

    logits_like, labels, lighting, rates, read = [], [], [], [], []
    for k, it in enumerate(items):
        observed = None if reader is None else partial(_observed, reader, it.path, read)
        probs = classifier.probabilities(it.path, observed=observed)
        # log of the calibrated probabilities: evaluation() re-applies T = 1 to them
        logits_like.append([np.log(max(probs[v], 1e-12)) for v in VIDEO_TYPES])
        labels.append(it.label)
        lighting.append(it.lighting)
        rates.append(probe(it.path)[1])
        if progress:
            sys.stderr.write(f"\rtest {k + 1}/{len(items)}")
            sys.stderr.flush()
    if progress:
        sys.stderr.write("\n")
    return logits_like, labels, lighting, rates, len(read)


def _observed(reader, video: Path, read: list) -> object:
    """The video's START and END detected, counted in ``read``."""
    read.append(video)
    return reader.observe(video)


def by_frame_rate(fps: Sequence[float], right: Sequence[bool]) -> dict[str, dict]:
    """Accuracy at each frame rate of the test videos (``"15"``: videos and accuracy): the
    classifier is to read a demo alike whatever the rate it was recorded at."""
    import numpy as np

    fps, ok = np.asarray(fps, dtype=float), np.asarray(right, dtype=bool)
    out = {}
    for rate in sorted(set(fps.tolist())):
        m = fps == rate
        out[f"{rate:g}"] = {"videos": int(m.sum()), "accuracy": float(ok[m].mean())}
    return out


def threshold_sweep(confidence, right, thresholds=SWEEP) -> list[dict]:
    """For each threshold: how many demos the runner would hold for the operator (top
    probability below it) and how many it would act on wrongly (sure, but wrong)."""
    import numpy as np

    conf, ok = np.asarray(confidence), np.asarray(right, dtype=bool)
    rows = []
    for t in thresholds:
        sure = conf >= t
        rows.append(
            {"threshold": t, "held": int((~sure).sum()), "wrong_and_not_held": int((sure & ~ok).sum())}
        )
    return rows


def latency(classifier, video: Path, runs: int, reader=None) -> dict:
    """Median decode+inference time of one demo, and the two parts apart. Each run decodes
    the demo afresh (a job's decoded demo is cached for its other stages). With an
    :class:`.objects.ObjectReader` its START and END are detected on a second thread, as
    DETECT detects them beside CLASSIFY, and a run waits for them where the classifier
    asks for them; their detection's own time is reported apart. Each run's detection is
    finished before the next run begins, untimed, as DETECT would collect it."""

    from mlmd.host import cpu_ticks, python_speed, steal_since
    from mlmd.video import forget_decoded

    from .video import probe

    count, fps = probe(video)
    total, decode, infer, objects = [], [], [], []
    lookahead = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lookahead")

    def detected() -> object:
        began = time.perf_counter()
        seen = reader.observe(video)
        objects.append(time.perf_counter() - began)
        return seen

    waited = []

    def classified():
        """One classification; the detection begun beside it (None: none), which the
        classifier waits for only where it is unsure (``read_objects_below``)."""
        if reader is None:
            classifier.probabilities(video)
            return None
        seen = lookahead.submit(detected)
        asked = []
        classifier.probabilities(video, observed=lambda: asked.append(1) or seen.result())
        waited.append(bool(asked))
        return seen

    with lookahead:
        for _ in range(3):
            forget_decoded()
            _finish(classified())
        objects.clear()
        waited.clear()
        speed = [round(python_speed(), 1)]
        ticks = cpu_ticks()
        for _ in range(runs):
            forget_decoded()
            t0 = time.perf_counter()
            beside = classified()
            total.append(time.perf_counter() - t0)
            _finish(beside)  # as DETECT collects it: the next run starts on an idle machine
            forget_decoded()
            t0 = time.perf_counter()
            inputs = classifier.inputs(video)  # the clip (and the demo's changes, if read)
            t1 = time.perf_counter()
            classifier.probabilities_of(*inputs)  # normalisation, every test-time view, softmax
            t2 = time.perf_counter()
            decode.append(t1 - t0)
            infer.append(t2 - t1)
    ms = lambda xs: round(1000 * statistics.median(xs), 1) if xs else None  # noqa: E731
    return {
        "video": str(video),
        "duration_s": round(count / fps, 2) if fps else None,
        "frames": count,
        "runs": runs,
        "median_ms": ms(total),
        "min_ms": round(1000 * min(total), 1),  # the machine's own speed when a shared CPU is busy
        "p90_ms": round(1000 * sorted(total)[int(0.9 * (len(total) - 1))], 1),
        "decode_median_ms": ms(decode),
        "inference_median_ms": ms(infer),
        # START and END detected beside the rest (None: not read), and whether the
        # classifier waited for them (it does where it is unsure without them)
        "objects_median_ms": ms(objects),
        "objects_waited_for": None if reader is None else all(waited),
        "cpu_steal": steal_since(ticks),  # the hypervisor's share of the CPU while timing
        # how fast the machine ran, before and after (it moves by a factor of two unstolen)
        "python_speed_before_after": [*speed, round(python_speed(), 1)],
    }


def _finish(beside) -> None:
    """Wait for a detection begun beside a classification (None: none)."""
    if beside is not None:
        beside.result()


def _nearest_5s(items) -> Path:
    """The test video whose length is nearest 5 s (the issue's latency demo). Every video
    is probed (about 2 ms each): the items come sorted by video type, and the first few
    dozen may all be of one type and length."""
    from .video import probe

    best, gap = None, None
    for it in items:
        count, fps = probe(it.path)
        if fps > 0 and (gap is None or abs(count / fps - 5.0) < gap):
            best, gap = it.path, abs(count / fps - 5.0)
    if best is None:
        raise ValueError("no test video with a frame rate for the latency run")
    return best


def _for(classifier, reader):
    """The reader for a classifier that reads the demo's objects, else None."""
    return reader if classifier.reads_demo_objects else None


def run_bench(args: argparse.Namespace) -> int:
    from mlmd.components import StageError
    from mlmd.config import ConfigError

    from . import training_items
    from .changes import count_head_flops
    from .classifier import VcmClassifier, resolved_precision
    from .dataset import scan
    from .model import TimeSformer, count_flops, count_parameters
    from .objects import ObjectReader
    from .ship import sha256
    from .train import TrainSettings, train

    try:
        stack = ExitStack()
        test_items = scan(args.test)
        regimes = [r.strip().upper() for r in args.regimes.split(",") if r.strip()]
        bad = [r for r in regimes if r not in REGIMES]
        if bad:
            raise ValueError(f"--regimes: unknown {bad}; expected S and/or N")
        report: dict = {
            "machine": machine(),
            "threads": args.threads,
            "views": args.views,
            "precision": resolved_precision(args.precision),
            "test_set": {"root": str(args.test), "videos": len(test_items)},
            "paper": PAPER,
            "regimes": {},
        }
        if len(test_items) < 300:
            print(f"mlmd bench vcm: warning: {len(test_items)} test videos, fewer than 300", file=sys.stderr)
        last_classifier = None
        reader = stack.enter_context(ObjectReader(args.cell)) if args.cell is not None else None
        report["objects_cell"] = None if args.cell is None else str(args.cell)
        for r in regimes:
            weights = getattr(args, f"weights_{r.lower()}")
            entry: dict = {"videos_per_type": REGIMES[r]}
            if weights is None:
                if args.train is None:
                    raise ValueError(f"regime {r}: give --weights-{r.lower()} or a --train dataset")
                if args.train.resolve() == args.test.resolve():
                    raise ValueError("--train and --test are the same dataset; the test set must be held out")
                settings = TrainSettings(epochs=args.epochs, seed=args.seed, threads=args.threads)
                tr, val = training_items(args.train, REGIMES[r], settings.val_fraction, args.seed, True)
                run = args.out / r
                metrics = train(tr, val, settings, run, progress=not args.quiet, cache_dir=args.out / "cache")
                weights = run / "vcm.pt"
                entry["training"] = {
                    k: metrics[k] for k in ("data", "epochs_run", "best_epoch", "stopped_by")
                }
                entry["training"]["validation_accuracy"] = metrics.get("validation", {}).get("accuracy")
            clf = VcmClassifier(
                {
                    "weights": str(weights),
                    "threads": args.threads,
                    "views": args.views,
                    "precision": args.precision,
                }
            )
            clf.configure()
            entry["weights"] = str(weights)
            entry["weights_sha256"] = sha256(weights)
            entry["temperature"] = clf.loaded.temperature
            head = clf.loaded.changes
            entry["place_scales"] = None if head is None else list(head.place_scales)
            entry["objects_offered"] = reader is not None and clf.reads_demo_objects
            if clf.reads_demo_objects and reader is None:
                print(
                    f"mlmd bench vcm: regime {r}: its weights read the demo's objects; without --cell "
                    "they are classified without them",
                    file=sys.stderr,
                )
            entry["test"] = evaluate(clf, test_items, not args.quiet, args.threshold, _for(clf, reader))
            report["regimes"][r] = entry
            last_classifier = clf
        if last_classifier is not None:
            loaded = last_classifier.loaded
            cfg = loaded.config
            report["model"] = {
                "config": cfg.to_dict(),
                "parameters": count_parameters(TimeSformer(cfg)),
                "flops": count_flops(cfg),
            }
            if loaded.changes is not None:
                report["model"]["changes_head"] = {
                    "parameters": count_parameters(loaded.changes),
                    "flops": count_head_flops(loaded.changes),
                    "place_scales": list(loaded.changes.place_scales),
                }
            if loaded.objects is not None:
                report["model"]["objects_head"] = {
                    "parameters": count_parameters(loaded.objects),
                    "flops": count_head_flops(loaded.objects),
                }
            video = args.latency_video or _nearest_5s(test_items)
            report["latency"] = latency(last_classifier, video, args.runs, _for(last_classifier, reader))
    except (StageError, ValueError, ConfigError) as exc:
        print(f"mlmd bench vcm: {exc}", file=sys.stderr)
        return 2
    finally:
        stack.close()
    print(format_report(report))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2))
    return 0


def format_report(report: dict) -> str:
    """The report as a few readable lines."""
    mach = report["machine"]
    views = report.get("views", 1)
    precision = report.get("precision", "float32")
    lines = [
        f"machine: {mach['cpu']}, {mach['cores']} cores, {report['threads']} threads, {views} view(s), "
        f"{precision} stem"
    ]
    lines.append(f"test set: {report['test_set']['videos']} videos in {report['test_set']['root']}")
    for r, e in report["regimes"].items():
        t = e["test"]
        by_light = ", ".join(f"{k[9:]} {v:.1%}" for k, v in t.items() if k.startswith("accuracy_"))
        head = f"MLM({r}) {e['videos_per_type']}/type: accuracy {t['accuracy']:.1%}"
        share = t.get("objects_read_share")
        read = f", its objects read for {share:.0%} of the demos" if share is not None else ""
        lines.append(f"{head} ({by_light}), ECE {t['ece']:.3f}{read}")
        if t.get("not_held_accuracy") is not None:
            held, rest, wrong = t["held_for_operator"], t["not_held_accuracy"], t["wrong_and_not_held"]
            lines.append(
                f"  at confidence >= {t['threshold']:.2f}: {held:.0%} held for the operator, "
                f"{rest:.1%} right of the rest, {wrong:.1%} wrong unheld"
            )
        if t.get("threshold_sweep"):
            lines.append(
                f"  held / wrong unheld of {t['videos']}: "
                + ", ".join(
                    f"{r['threshold']:.1f}: {r['held']}/{r['wrong_and_not_held']}"
                    for r in t["threshold_sweep"]
                )
            )
        lines.append(
            "  recall: " + ", ".join(f"{k} {v:.0%}" for k, v in t["recall"].items() if v is not None)
        )
        if t.get("by_frame_rate"):
            lines.append(
                "  by frame rate: "
                + ", ".join(
                    f"{fps} fps {r['accuracy']:.1%} ({r['videos']})" for fps, r in t["by_frame_rate"].items()
                )
            )
    if "model" in report:
        m = report["model"]
        lines.append(
            f"model: {m['parameters'] / 1e6:.2f} M parameters, {m['flops'] / 1e9:.2f} GFLOPs "
            f"(paper: {PAPER['parameters'] / 1e6:.1f} M, {PAPER['flops'] / 1e9:.0f} GFLOPs)"
        )
        if "changes_head" in m:
            c = m["changes_head"]
            lines.append(f"  changes head beside it: {c['parameters']} parameters, {c['flops']} FLOPs")
        if "objects_head" in m:
            o = m["objects_head"]
            lines.append(f"  objects head beside it: {o['parameters']} parameters, {o['flops']} FLOPs")
    if "latency" in report:
        lt = report["latency"]
        lines.append(
            f"latency: {lt['median_ms']} ms median (decode {lt['decode_median_ms']}, inference "
            f"{lt['inference_median_ms']}"
            + (
                f"; START and END detected beside them {lt['objects_median_ms']}, "
                + ("waited for" if lt.get("objects_waited_for") else "not waited for: sure without them")
                if lt.get("objects_median_ms") is not None
                else ""
            )
            + f") for a {lt['duration_s']} s demo, {lt['runs']} runs"
            + (
                f"; CPU stolen by the hypervisor: {lt['cpu_steal']:.0%}"
                if lt.get("cpu_steal") is not None
                else ""
            )
            + (
                "; machine speed {} / {} k loops/s before / after".format(*lt["python_speed_before_after"])
                if lt.get("python_speed_before_after")
                else ""
            )
        )
    return "\n".join(lines)
