"""Ship a trained ``best.pt`` as the detector's default weights, with its manifest.

    python -m mlmd_plugins.detectors.ship RUN_DIR --command "mlmd train detector ..." \
        --train-images 200 [--as learned_n5.pt] --note "..."

copies RUN_DIR/best.pt (of ``mlmd train detector``, or of ``mlmd train refiner``, which
adds the refiner to a detector's file and copies the detector run's metrics) to
weights/learned.pt (the detector's default; ``--as`` another name for weights shipped
beside it, such as the 5-images-per-class run the bench reports) and records it in
weights/manifest.json, other entries kept: the exact command and seed, the training-set
size, the validation metrics of the epoch kept as best.pt and of the last one, the
file's sha256, size and parameter count (the manifest test checks them against the
files), and the refiner's training and validation where the file holds one.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
from pathlib import Path

import torch

from .learned.model import count_flops, count_parameters, network_of

WEIGHTS = Path(__file__).resolve().parent / "weights"


def ship(run: Path, command: str, train_images: int, note: str = "", name: str = "learned.pt") -> Path:
    """Copy ``run``/best.pt to ``weights/<name>`` and record it in the manifest."""
    target = WEIGHTS / name
    WEIGHTS.mkdir(exist_ok=True)
    shutil.copyfile(run / "best.pt", target)
    state = torch.load(target, map_location="cpu", weights_only=False)
    model = network_of(state)
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines() if x.strip()]
    evaluated = [x for x in lines if "map50" in x]
    # best.pt is the evaluated epoch of the highest mAP@0.5:0.95 (the first of equals)
    kept = max(evaluated, key=lambda x: x["map50_95"]) if evaluated else None
    entry = {
        "command": command,
        "seed": state["train"]["seed"],
        "train": state["train"],
        "train_images": train_images,
        "epochs_run": lines[-1]["epoch"] if lines else 0,
        "validation": kept,
        "validation_last": evaluated[-1] if evaluated else None,
        "sha256": hashlib.sha256(target.read_bytes()).hexdigest(),
        "bytes": target.stat().st_size,
        "parameters": count_parameters(model),
        "gflops_at_input": count_flops(model, int(state["size"])) / 1e9,
        "names": state["names"],
        "note": note,
    }
    if state.get("refiner"):
        entry["refiner"] = _refiner_entry(run, state)
    path = WEIGHTS / "manifest.json"
    manifest = json.loads(path.read_text()) if path.is_file() else {"weights": {}}
    manifest["weights"][target.name] = entry
    path.write_text(json.dumps(manifest, indent=1) + "\n")
    return target


def _refiner_entry(run: Path, state: dict) -> dict:
    """The refiner's training settings, kept epoch's validation and size."""
    from .learned.refine import Refiner

    lines = [json.loads(x) for x in (run / "refiner_metrics.jsonl").read_text().splitlines() if x.strip()]
    kept = [x for x in lines if x.get("kept")]
    refiner = Refiner(len(state["names"]), int(state["refiner"]["width"]))
    return {
        "train": state["refiner"]["train"],
        "epochs_run": lines[-1]["epoch"] if lines else 0,
        "validation": kept[-1] if kept else None,
        "parameters": count_parameters(refiner),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("run", type=Path)
    parser.add_argument("--command", required=True)
    parser.add_argument("--train-images", type=int, required=True)
    parser.add_argument("--note", default="")
    parser.add_argument("--as", dest="name", default="learned.pt", help="file name under weights/")
    args = parser.parse_args()
    print(ship(args.run, args.command, args.train_images, args.note, args.name))


if __name__ == "__main__":
    main()
