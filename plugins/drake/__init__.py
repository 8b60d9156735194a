"""The IRB120 in Drake: kinematics, motion planning and the simulated cell (issue 7).

Registers the motion planner ``drake``, the robot backend ``drake_sim`` and the command
``mlmd bench plan``. Drake is imported inside the factories and submodules only, so
loading this plugin costs nothing until a cell selects one of its components.
"""

from __future__ import annotations

from mlmd import hookimpl


def _planner(context):
    from mlmd_plugins.drake.planner import DrakePlanner

    return DrakePlanner(context)


def _backend(context):
    from mlmd_plugins.drake.backend import DrakeSimBackend

    return DrakeSimBackend(context)


@hookimpl
def register_planners(register):
    register("drake", _planner)


@hookimpl
def register_backends(register):
    register("drake_sim", _backend)


@hookimpl
def register_commands(register):
    from mlmd_plugins.drake import bench

    register(
        ("bench", "plan"), "benchmark the Drake planner on random reachable scenes", bench.setup, bench.run
    )
