"""``mlmd bench detect``: accuracy, geometry and speed of the detectors on a labelled set.

The set is a detection dataset written by ``mlmd synth detection`` (RGB, depth, YOLO
labels and ground-truth JSON with base-frame poses), every image of it. For each detector
and lighting condition: mAP@0.5, mAP@0.5:0.95, AP@0.5 per class; the centre error (mm,
in the base frame's xy plane) and the height error (mm, dragged objects) of detections
matched to ground truth (same class, IoU >= 0.5); latency per scene on the set threads,
after one untimed warm-up scene. The learned detector is run once per weights file given
(5 and 20 images per class); the opencv detector is training-free and reported once.
Every entry is checked against issue 5's targets (:data:`TARGETS`).
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from mlmd.config import CellConfig
from mlmd.model import SceneCapture

from .metrics import ImageResult, evaluate, iou_matrix

YOLOV8N = {"params_m": 3.2, "gflops_640": 8.7}

#: Issue 5's targets: per lighting condition for 20 images per class (and for the
#: training-free detector); mAP@0.5 alone for 5 per class; latency for every detector.
TARGETS = {
    "map50_at_20_per_class": 0.99,
    "map50_at_5_per_class": 0.95,
    "centre_error_mm": 2.0,
    "height_error_mm": 2.0,
    "latency_ms": 40.0,
}


@dataclass(frozen=True)
class BenchImage:
    name: str
    lighting: str
    capture: SceneCapture
    truth: list[Mapping]


def load_bench_set(data_yaml: Path, cell: CellConfig) -> list[BenchImage]:
    """Every image of a synthetic detection set with its depth and ground truth."""
    root = Path(data_yaml).parent
    k, pose = cell.camera.intrinsics.intrinsics(), cell.camera.pose.pose()
    out = []
    for image in sorted((root / "images").glob("*/*.png")):
        split = image.parent.name
        depth = cv2.imread(str(root / "depth" / split / image.name), cv2.IMREAD_UNCHANGED)
        truth = json.loads((root / "truth" / split / f"{image.stem}.json").read_text())
        rgb = cv2.cvtColor(cv2.imread(str(image)), cv2.COLOR_BGR2RGB)
        lighting = truth.get("look", {}).get("lighting") or ("dim" if "dim" in image.stem else "bright")
        objects = [o for o in truth["objects"] if o["box"] is not None]
        out.append(BenchImage(image.stem, lighting, SceneCapture(rgb, depth, k, pose), objects))
    return out


def bench_detector(detector, images: list[BenchImage], names: tuple[str, ...]) -> dict:
    """Metrics of one detector over ``images``, overall and per lighting condition."""
    from mlmd.host import cpu_ticks, steal_since

    if images:
        detector.detect(images[0].capture)  # warm-up: lazy imports, cached camera maps
    per_image = []
    ticks = cpu_ticks()
    for item in images:
        start = time.perf_counter()
        scene = detector.detect(item.capture)
        per_image.append((item, scene, time.perf_counter() - start))
    # the hypervisor's share of the CPU while timing: the latency is only comparable at ~0
    report: dict = {"cpu_steal": steal_since(ticks), "all": _summarise(per_image, names)}
    for lighting in ("bright", "dim"):
        subset = [p for p in per_image if p[0].lighting == lighting]
        if subset:
            report[lighting] = _summarise(subset, names)
    return report


def _summarise(per_image, names: tuple[str, ...]) -> dict:
    index = {n: i for i, n in enumerate(names)}
    results, centre_mm, height_mm = [], [], []
    for item, scene, _ in per_image:
        boxes = np.array([o.box for o in scene.objects], float).reshape(-1, 4)
        gt_boxes = np.array([o["box"] for o in item.truth], float).reshape(-1, 4)
        gt_classes = np.array([index.get(o["class_name"], -1) for o in item.truth], int)
        classes = np.array([index.get(o.class_name, -1) for o in scene.objects], int)
        scores = np.array([o.score for o in scene.objects], float)
        results.append(ImageResult(boxes, scores, classes, gt_boxes, gt_classes))
        ious = iou_matrix(gt_boxes, boxes)
        for g, truth in enumerate(item.truth):
            same = np.where(classes == gt_classes[g], ious[g], 0.0) if len(boxes) else np.zeros(0)
            if len(same) == 0 or same.max() < 0.5:
                continue
            obj = scene.objects[int(np.argmax(same))]
            tx, ty, tz = truth["position"]
            centre_mm.append(1000.0 * float(np.hypot(obj.position[0] - tx, obj.position[1] - ty)))
            if truth["category"] == "dragged":
                height_mm.append(1000.0 * abs(obj.height - tz))
    metrics = evaluate(results, names)
    latency = [t for *_, t in per_image]

    def stats(values: list[float]) -> dict:
        if not values:
            return {"mean": None, "p95": None, "max": None, "n": 0}
        v = np.array(values)
        return {
            "mean": float(v.mean()),
            "p95": float(np.percentile(v, 95)),
            "max": float(v.max()),
            "n": len(v),
        }

    return {
        "images": len(per_image),
        **metrics,
        "centre_error_mm": stats(centre_mm),
        "height_error_mm": stats(height_mm),
        "latency_ms": {
            "mean": 1000 * float(np.mean(latency)),
            "median": 1000 * float(np.median(latency)),
            "p95": 1000 * float(np.percentile(latency, 95)),
        },
    }


def check_targets(entry: Mapping, per_class: int | None) -> dict:
    """Which of :data:`TARGETS` one detector's report meets: ``per_class`` is its training
    images per class (None: training-free, held to the 20-per-class targets)."""
    out: dict = {}
    need = TARGETS["map50_at_5_per_class"] if per_class is not None and per_class < 20 else None
    for cond in ("bright", "dim"):
        if cond not in entry:
            continue
        c = entry[cond]
        if need is not None:
            out[f"{cond}_map50>={need}"] = c["map50"] >= need
            continue
        need20 = TARGETS["map50_at_20_per_class"]
        out[f"{cond}_map50>={need20}"] = c["map50"] >= need20
        for key in ("centre_error_mm", "height_error_mm"):
            mean = c[key]["mean"]
            out[f"{cond}_{key}<={TARGETS[key]}"] = mean is not None and mean <= TARGETS[key]
    out[f"latency_ms<{TARGETS['latency_ms']}"] = entry["all"]["latency_ms"]["mean"] < TARGETS["latency_ms"]
    out["all_met"] = all(out.values())
    return out


def machine() -> dict:
    """What the timings were taken on."""
    import torch

    from mlmd.host import machine_facts

    return machine_facts(torch=torch.__version__, opencv=cv2.__version__, numpy=np.__version__)


def table(report: Mapping) -> str:
    """The report as a plain-text table: one row per detector and lighting condition."""
    head = (
        f"{'detector':16s} {'train/cls':>9s} {'light':6s} {'mAP50':>6s} {'50-95':>6s} {'centre':>7s} "
        f"{'height':>7s} {'ms':>6s} {'params':>11s} {'GFLOPs':>7s}  worst classes (AP50)"
    )
    lines = [head, "-" * len(head)]
    for name, r in report["detectors"].items():
        per = r.get("images_per_class")
        train = str(per) if per is not None else ("all" if "weights" in r else "none")
        params = "-" if "params_m" not in r else f"{r['params_m']:.2f}M"
        if "refiner" in r:  # the refiner's beside the detector's
            params += f"+{r['refiner']['params_m']:.2f}M"
        flops = "-" if "gflops_at_input" not in r else f"{r['gflops_at_input']:.2f}@{r['input_size']}"
        for cond in ("bright", "dim"):
            if cond not in r:
                continue
            c = r[cond]
            worst = sorted(c["per_class_ap50"].items(), key=lambda kv: kv[1])[:2]
            lines.append(
                f"{name:16s} {train:>9s} {cond:6s} {c['map50']:6.3f} {c['map50_95']:6.3f} "
                f"{_mm(c['centre_error_mm']['mean'])} {_mm(c['height_error_mm']['mean'])} "
                f"{c['latency_ms']['mean']:6.1f} {params:>11s} {flops:>7s}  "
                + ", ".join(f"{k} {v:.3f}" for k, v in worst)
            )
        met = r.get("targets", {})
        missed = [k for k, v in met.items() if k != "all_met" and not v]
        steal = r.get("cpu_steal")
        stolen = f"; CPU stolen by the hypervisor while timing: {steal:.0%}" if steal is not None else ""
        lines.append(
            f"{'':16s} targets: {'all met' if met.get('all_met') else 'missed ' + ', '.join(missed)}{stolen}"
        )
    y = report.get("yolov8n", YOLOV8N)
    lines.append(
        f"(YOLOv8n: {y['params_m']} M parameters, {y['gflops_640']} GFLOPs at 640; GFLOPs@the network's "
        "input size; centre, height in mm; ms: mean a scene; +: the refiner's parameters, its GFLOPs a box "
        "in the JSON)"
    )
    return "\n".join(lines)


def _mm(value: float | None) -> str:
    return f"{value:7.2f}" if value is not None else f"{'-':>7s}"


def model_size(weights: Path) -> dict:
    """Parameters (M) and GFLOPs at the network's input and at 640 of a weights file."""
    import torch

    from .learned.model import count_flops, count_parameters, network_of

    state = torch.load(weights, map_location="cpu", weights_only=False)
    model = network_of(state)
    limit = (state.get("train") or {}).get("limit")
    out = {
        "training_images": limit,
        "images_per_class": None if limit is None else limit // max(len(state["names"]), 1),
        "params_m": count_parameters(model) / 1e6,
        "input_size": int(state["size"]),
        "gflops_at_input": count_flops(model, int(state["size"])) / 1e9,
        "gflops_640": count_flops(model, 640) / 1e9,
        "yolov8n": YOLOV8N,
    }
    if state.get("refiner"):
        out["refiner"] = _refiner_size(state)
    return out


def _refiner_size(state: Mapping) -> dict:
    """Parameters (M) and GFLOPs per box of a weights file's refiner."""
    import torch

    from .learned.model import count_parameters, flops_of
    from .learned.refine import CROP, Refiner

    refiner = Refiner(len(state["names"]), int(state["refiner"]["width"]))
    flops = flops_of(refiner, torch.zeros(1, 4, CROP, CROP), torch.zeros(1, 2))
    return {"params_m": count_parameters(refiner) / 1e6, "gflops_per_box": flops / 1e9}
