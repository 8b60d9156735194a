"""The command-line commands of the detectors plugin (argparse only at import time)."""

from __future__ import annotations

from collections.abc import Callable


def register_all(register: Callable[..., None]) -> None:
    """Register every command of this plugin with ``register(path, help, setup, run)``."""
