"""The hook specifications of mlmd.

Two kinds of hooks:

* **Registration hooks** (``register_*``) hand the plugin a ``register`` callback, as
  simonw/llm does. A plugin calls it once per component it offers, with a unique name
  and a factory taking a :class:`mlmd.components.ComponentContext`. The cell config then
  chooses, by name, which registered component serves each stage. Factories run only for
  selected components, so a plugin should import its heavy dependencies inside them.
* **Observer hooks** (``before_state``, ``after_state``, ``state_error``) are called
  around every state of every job. They must be quick and must not raise; an exception
  in an observer is logged and never fails the job.

A plugin module implements hooks with ``@mlmd.hookimpl``. A function so marked whose
name is not a hook below fails at start-up (see :mod:`mlmd.plugins`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import pluggy

if TYPE_CHECKING:
    from mlmd.components import Factory, TaskTemplate
    from mlmd.machine import Outcome, State
    from mlmd.model import JobRequest

PROJECT = "mlmd"
hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)

#: ``register(name, factory)`` as handed to each component registration hook.
Register = Callable[[str, "Factory"], None]


# --------------------------------------------------------------------------- components


@hookspec
def register_demo_sources(register: Register) -> None:
    """Register demo sources: components that give a job's demonstration video.

    The factory's product implements :class:`mlmd.components.DemoSource`. Examples: the
    job folder's video file; a camera that records a demo when a job asks for one.
    """


@hookspec
def register_scene_sources(register: Register) -> None:
    """Register scene sources: components that capture the current scene in RGB-D.

    The product implements :class:`mlmd.components.SceneSource` and returns captures
    with the intrinsics and camera pose of the cell config (or of the device itself).
    """


@hookspec
def register_classifiers(register: Register) -> None:
    """Register demo classifiers (the paper's VCM).

    The product implements :class:`mlmd.components.DemoClassifier` and returns a
    :class:`mlmd.model.TaskLabel` with the probability of every video type.
    """


@hookspec
def register_detectors(register: Register) -> None:
    """Register object detectors (the paper's ODM).

    The product implements :class:`mlmd.components.Detector`: classes, categories by the
    cell config's class table, heights from depth (eq. 2), base-frame positions, crops.
    """


@hookspec
def register_task_templates(register: Callable[[TaskTemplate], None]) -> None:
    """Register task templates, the tasks mlmd can learn.

    Unlike the other registration hooks, ``register`` takes the template itself (an
    object implementing :class:`mlmd.components.TaskTemplate`), keyed by its ``task``
    number; two templates with the same number are an error at start-up. All registered
    templates are available to every job: the classifier's label chooses among them.
    """


@hookspec
def register_predictors(register: Register) -> None:
    """Register action predictors: prompt + detected scene -> pick-and-place steps.

    The product implements :class:`mlmd.components.ActionPredictor`. A learned policy
    (VIMA-style) plugs in here.
    """


@hookspec
def register_planners(register: Register) -> None:
    """Register motion planners: steps -> collision-checked, time-parameterised motion.

    The product implements :class:`mlmd.components.MotionPlanner`.
    """


@hookspec
def register_backends(register: Register) -> None:
    """Register robot backends that execute plans (a simulation, a real controller).

    The product implements :class:`mlmd.components.RobotBackend`. Every plan passes the
    safety gate before it reaches a backend.
    """


@hookspec
def register_commands(register: Callable[..., None]) -> None:
    """Register command-line commands under ``mlmd``.

    ``register(path, help, setup, run)``: ``path`` is the command's words, such as
    ``("bench", "plan")`` or ``("synth",)``; ``setup(parser)`` adds arguments to an
    ``argparse.ArgumentParser``; ``run(args) -> int`` runs it and returns the exit code.
    """


# --------------------------------------------------------------------------- observers


@hookspec
def before_state(job: JobRequest, state: State) -> None:
    """Called when a job enters ``state``, before its stage runs."""


@hookspec
def after_state(job: JobRequest, state: State, outcome: Outcome, detail: str) -> None:
    """Called when a job's stage in ``state`` has ended with ``outcome``.

    The transition has already been journaled when this is called.
    """


@hookspec
def state_error(job: JobRequest, state: State, error: BaseException) -> None:
    """Called when a job's stage in ``state`` raised ``error``; the job then fails."""
