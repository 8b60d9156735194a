"""Ship a trained run as the embedded default: copy its vcm.pt and write the manifest.

    python -m mlmd_plugins.vcm.ship RUN_DIR [--as vcm_s.pt] [--data-note TEXT]

The embedded default is ``weights/vcm.pt`` with ``weights/manifest.json``; other files
shipped beside it (``--as vcm_s.pt``: the 10-per-type regime, so the benchmark can be
rerun without training) get their own ``<stem>.manifest.json``. The manifest records
how the file was made (the exact training command and seed, the data it saw), what it
scored on validation, and its sha256 and size, so a test can tell that the shipped file
is the one described.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
from pathlib import Path

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
MAX_BYTES = 20 * 1024 * 1024


def sha256(path: Path) -> str:
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def manifest_path(weights: Path) -> Path:
    """The manifest beside a shipped weights file: ``manifest.json`` for the default
    ``vcm.pt``, ``<stem>.manifest.json`` for any other."""
    weights = Path(weights)
    name = "manifest.json" if weights.name == "vcm.pt" else f"{weights.stem}.manifest.json"
    return weights.parent / name


def ship(run: Path, dest: Path = WEIGHTS_DIR, data_note: str = "", name: str = "vcm.pt") -> dict:
    """Copy ``run/vcm.pt`` to ``dest/name`` and write its manifest; return the manifest."""
    run, dest = Path(run), Path(dest)
    if Path(name).name != name or not name.endswith(".pt"):
        raise ValueError(f"name must be a plain file name ending in .pt, got {name!r}")
    metrics = json.loads((run / "metrics.json").read_text())
    src = run / "vcm.pt"
    if src.stat().st_size > MAX_BYTES:
        raise ValueError(f"{src}: {src.stat().st_size} bytes, over the {MAX_BYTES} byte limit")
    dest.mkdir(parents=True, exist_ok=True)
    target = dest / name
    tmp = target.with_suffix(".tmp")
    shutil.copyfile(src, tmp)
    tmp.replace(target)  # atomic: a classifier loading the old file meanwhile reads all of it
    manifest = {
        "file": name,
        "sha256": sha256(target),
        "bytes": target.stat().st_size,
        "command": metrics["command"],
        "seed": metrics["settings"]["seed"],
        "data": metrics["data"],
        "data_note": data_note,
        "model": metrics["settings"]["model"],
        "parameters": metrics["parameters"],
        "flops": metrics["flops"],
        "epochs_run": metrics["epochs_run"],
        "best_epoch": metrics["best_epoch"],
        "stopped_by": metrics["stopped_by"],
        "temperature": metrics["temperature"],
        "validation": {k: v for k, v in metrics.get("validation", {}).items() if k != "confusion"},
    }
    if "init" in metrics:  # fine-tuned from a pretrained backbone: how that was made
        manifest["pretraining"] = metrics["init"]
    if "changes_head" in metrics:  # the demo's changes head beside the network
        manifest["changes_head"] = metrics["changes_head"]
        manifest["validation_timesformer"] = {
            k: v for k, v in metrics.get("validation_timesformer", {}).items() if k != "confusion"
        }
    if "objects_head" in metrics:  # the demo's objects head beside it, and the output without it
        manifest["objects_head"] = metrics["objects_head"]
        manifest["validation_without_objects"] = {
            k: v for k, v in metrics.get("validation_without_objects", {}).items() if k != "confusion"
        }
    if "base" in metrics:  # a head added to an earlier file: that file and how it was made
        manifest["base"] = metrics["base"]
    manifest_path(target).write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--dest", type=Path, default=WEIGHTS_DIR)
    parser.add_argument("--as", dest="name", default="vcm.pt", help="file name in --dest (default vcm.pt)")
    parser.add_argument("--data-note", default="")
    args = parser.parse_args()
    m = ship(args.run, args.dest, args.data_note, args.name)
    target = args.dest / args.name
    print(f"shipped {target} ({m['bytes']} bytes, sha256 {m['sha256'][:12]}...)")
    print(f"manifest {manifest_path(target)}")


if __name__ == "__main__":
    main()
