"""Action predictors (issue 8): the "grounded" predictor for the six tasks, the paper's
baseline "vima_oneshot", and ``mlmd bench tasks``
(the paper's Table IV in the simulated cell).

Heavy modules (OpenCV, Drake, the synthetic renderer) are imported inside the factories
and the command, so that ``mlmd --help`` stays fast.
"""

from __future__ import annotations

from mlmd import hookimpl


def _grounded(context):
    from .grounded import GroundedPredictor

    return GroundedPredictor(context)


def _vima_oneshot(context):
    from .vima import VimaOneShot

    return VimaOneShot(context)


@hookimpl
def register_predictors(register):
    register("grounded", _grounded)
    register("vima_oneshot", _vima_oneshot)


def _setup_bench(parser):
    from .bench import setup

    setup(parser)


def _run_bench(args):
    from .bench import run

    return run(args)


@hookimpl
def register_commands(register):
    register(
        ("bench", "tasks"),
        "the paper's Table IV in the simulated cell: success per task and predictor, bright and dim",
        _setup_bench,
        _run_bench,
    )
