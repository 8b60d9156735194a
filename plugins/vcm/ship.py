"""Ship a trained run as the embedded default: copy its vcm.pt and write the manifest.

    python -m mlmd_plugins.vcm.ship RUN_DIR [--data-note TEXT]

The manifest records how the file was made (the exact training command and seed, the
data it saw), what it scored on validation, and its sha256 and size, so a test can tell
that the shipped file is the one described.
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


def ship(run: Path, dest: Path = WEIGHTS_DIR, data_note: str = "") -> dict:
    """Copy ``run/vcm.pt`` to ``dest`` and write ``dest/manifest.json``; return it."""
    run, dest = Path(run), Path(dest)
    metrics = json.loads((run / "metrics.json").read_text())
    src = run / "vcm.pt"
    if src.stat().st_size > MAX_BYTES:
        raise ValueError(f"{src}: {src.stat().st_size} bytes, over the {MAX_BYTES} byte limit")
    dest.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(src, dest / "vcm.pt")
    manifest = {
        "file": "vcm.pt",
        "sha256": sha256(dest / "vcm.pt"),
        "bytes": (dest / "vcm.pt").stat().st_size,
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
    (dest / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run", type=Path)
    parser.add_argument("--dest", type=Path, default=WEIGHTS_DIR)
    parser.add_argument("--data-note", default="")
    args = parser.parse_args()
    m = ship(args.run, args.dest, args.data_note)
    print(f"shipped {args.dest / 'vcm.pt'} ({m['bytes']} bytes, sha256 {m['sha256'][:12]}...)")


if __name__ == "__main__":
    main()
