"""The six tasks of the paper as task-template plugins, and `mlmd bench prompt` (issue 6)."""

from __future__ import annotations

from mlmd import hookimpl


@hookimpl
def register_task_templates(register):
    from .templates import ALL_TASKS

    for template in ALL_TASKS:
        register(template())


@hookimpl
def register_commands(register):
    from . import bench

    register(
        ("bench", "prompt"), "the paper's prompt-generation check over synthetic jobs", bench.setup, bench.run
    )
