"""Writing calibration results into a cell config file, keeping the rest of the file.

The update is line based, so comments, key order and layout elsewhere survive: inside the
top-level ``camera:`` block the entries ``intrinsics:`` and ``pose:`` (each with its
nested lines) are replaced by one flow-style line each, and ``pose_reprojection_error_px:``
is replaced or added. The result is parsed again and must equal the old file's data with
just those keys changed, and must pass the cell config's own validation, before it is
written. Where the file's layout defeats the line-based update (``camera`` written in flow
style, say) the file is rewritten from its data by PyYAML, in the same key order but
without its comments. Either way the old file is first copied to ``<file>.bak``.
"""

from __future__ import annotations

import copy
import os
import re
import shutil
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from mlmd.config import CellConfig, ConfigError, parse

REWRITE_HEADER = (
    "# Rewritten by mlmd calibrate, which could not update this file line by line; its\n"
    "# comments are in the .bak copy beside it.\n"
)


def _indent(line: str) -> int:
    return len(line) - len(line.lstrip(" "))


def _is_content(line: str) -> bool:
    stripped = line.strip()
    return bool(stripped) and not stripped.startswith("#")


def _block_end(lines: list[str], start: int, indent: int) -> int:
    """Index after the entry starting at ``start``: its own line and deeper-indented lines.

    Blank and comment lines right after the entry belong to what follows, not to it.
    """
    end = start + 1
    last = start + 1
    while end < len(lines):
        if _is_content(lines[end]):
            if _indent(lines[end]) <= indent:
                break
            last = end + 1
        end += 1
    return last


def _flow(key: str, value: Any, indent: int) -> str:
    """One line ``key: value`` with the value in YAML flow style, as PyYAML writes it."""
    text = yaml.safe_dump(value, default_flow_style=True, sort_keys=False, width=10_000)
    text = text.strip().removesuffix("...").strip()  # a scalar document ends with '...'
    return f"{' ' * indent}{key}: {text}\n"


def _line_update(text: str, updates: Mapping[str, Any]) -> str | None:
    """``text`` with ``camera.<key>`` replaced for each update, or None if the layout defeats it."""
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines[-1] += "\n"
    heads = [i for i, line in enumerate(lines) if re.match(r"camera:\s*(#.*)?$", line.rstrip("\n"))]
    if len(heads) != 1:
        return None
    head = heads[0]
    end = _block_end(lines, head, 0)
    children = [i for i in range(head + 1, end) if _is_content(lines[i])]
    if not children:
        return None
    indent = _indent(lines[children[0]])
    if indent == 0:
        return None
    for key, value in updates.items():
        pattern = re.compile(rf"{' ' * indent}{re.escape(key)}\s*:")
        found = [i for i in range(head + 1, end) if pattern.match(lines[i]) and _indent(lines[i]) == indent]
        new = _flow(key, value, indent)
        if found:
            start = found[0]
            stop = _block_end(lines, start, indent)
            lines[start:stop] = [new]
            end += 1 - (stop - start)
        else:
            lines.insert(end, new)
            end += 1
    return "".join(lines)


def apply_camera_updates(path: Path, updates: Mapping[str, Any]) -> tuple[str, bool]:
    """The new text of cell config ``path`` with ``camera.<key>`` set for each update.

    Returns (text, kept_comments). Raises ConfigError naming the file when it cannot be
    read or when the updated config would not be valid.
    """
    try:
        text = path.read_text()
        data = yaml.safe_load(text)
    except OSError as exc:
        raise ConfigError(path, "", f"cannot read the file: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(path, "", f"not valid YAML: {getattr(exc, 'problem', exc)}") from None
    if not isinstance(data, dict) or not isinstance(data.get("camera"), dict):
        raise ConfigError(path, "camera", "expected a mapping with intrinsics and pose")
    expected = copy.deepcopy(data)
    expected["camera"].update(copy.deepcopy(dict(updates)))
    parse(CellConfig, expected, file=path)  # the result must still be a valid cell config

    new_text = _line_update(text, updates)
    if new_text is not None:
        try:
            if yaml.safe_load(new_text) == expected:
                return new_text, True
        except yaml.YAMLError:
            pass
    dumped = yaml.safe_dump(expected, sort_keys=False, default_flow_style=None, width=100)
    return REWRITE_HEADER + dumped, False


def write_camera_updates(path: Path, updates: Mapping[str, Any]) -> tuple[Path, bool]:
    """Update ``camera.<key>`` in the cell config file ``path`` after copying it to ``.bak``.

    The new file is written to a temporary file and renamed over the old one, so a crash
    never leaves half a config. Returns (backup path, kept_comments).
    """
    path = Path(path)
    new_text, kept = apply_camera_updates(path, updates)
    backup = path.with_name(path.name + ".bak")
    shutil.copy2(path, backup)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(new_text)
            f.flush()
            os.fsync(f.fileno())
        shutil.copymode(backup, tmp)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return backup, kept
