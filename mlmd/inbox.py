"""The inbox: one folder per job, taken only when complete and moved so it is taken once.

A folder is complete when it holds a ``READY`` marker, or when nothing in it has changed
for the cell's ``inbox_settle_s`` (for tools that cannot write a marker). Folders whose
names start with ``.`` are being written and are skipped. Taking a folder is a rename
into the job's record, which is atomic: two daemons, or two scans, cannot both take it.
"""

from __future__ import annotations

import errno
import os
import shutil
import time
from collections.abc import Iterator
from pathlib import Path

from mlmd.jobfiles import READY_MARKER


def _latest_change(folder: Path) -> float:
    latest = folder.stat().st_mtime
    for root, dirs, files in os.walk(folder):
        for name in dirs + files:
            try:
                latest = max(latest, (Path(root) / name).stat().st_mtime)
            except FileNotFoundError:
                continue  # removed while we looked: the folder is still changing
    return latest


def complete_folders(inbox: Path, settle_s: float, now: float | None = None) -> Iterator[Path]:
    """The inbox folders ready to be taken, oldest first."""
    if not inbox.is_dir():
        return
    now = time.time() if now is None else now
    candidates = [p for p in inbox.iterdir() if p.is_dir() and not p.name.startswith(".")]
    for folder in sorted(candidates, key=lambda p: p.stat().st_mtime):
        try:
            if (folder / READY_MARKER).exists() or now - _latest_change(folder) >= settle_s:
                yield folder
        except FileNotFoundError:
            continue


def take(folder: Path, destination: Path) -> Path:
    """Move ``folder`` to ``destination`` (rename; copy and delete across filesystems)."""
    destination.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.rename(folder, destination)
    except OSError as exc:
        if exc.errno != errno.EXDEV:  # another filesystem: copy instead
            raise
        shutil.copytree(folder, destination)
        shutil.rmtree(folder)
    (destination / READY_MARKER).unlink(missing_ok=True)
    return destination
