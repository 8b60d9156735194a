"""The RAPID modules an integrator loads on the controller (docs/rapid_install.md).

A package only so that the ``.mod`` files ship as package data with mlmd.
"""

from __future__ import annotations

from pathlib import Path

MODULES = ("MlmdComm.mod", "MlmdMotion.mod")


def module_paths() -> tuple[Path, ...]:
    """The shipped RAPID modules' files, to copy to the controller."""
    here = Path(__file__).resolve().parent
    return tuple(here / name for name in MODULES)
