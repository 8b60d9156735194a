"""Logging through structlog: JSON lines when not on a terminal, the console renderer on one.

Each job's log lines carry its ``job_id`` (bound with :func:`structlog.contextvars`), so a
journalctl search for one job finds all of its lines.
"""

from __future__ import annotations

import logging
import sys

import structlog


def configure_logging(level: str = "info", json: bool | None = None) -> None:
    """Set up structlog once for the process; ``json`` defaults to "stderr is not a tty"."""
    if json is None:
        json = not sys.stderr.isatty()
    renderer = structlog.processors.JSONRenderer() if json else structlog.dev.ConsoleRenderer()
    structlog.configure(
        processors=[
            structlog.contextvars.merge_contextvars,
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            structlog.processors.format_exc_info if json else structlog.dev.set_exc_info,
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(logging.getLevelName(level.upper())),
        # sys.stderr looked up at each use, not now: it may be replaced (tests capture it)
        logger_factory=lambda *_: structlog.PrintLogger(file=sys.stderr),
        cache_logger_on_first_use=False,
    )


def get_logger(name: str = "mlmd") -> structlog.typing.FilteringBoundLogger:
    return structlog.get_logger(name)
