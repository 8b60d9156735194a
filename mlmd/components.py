"""The interfaces of the components that plugins register, one per stage of a job.

A plugin registers a *factory* for each component (see hookspecs.py); the core builds
only the components the cell config selects, so an unused plugin costs nothing at
start-up. Every component follows the same lifecycle, after ROS 2 lifecycle nodes:

    factory(context) -> configure() -> activate() -> ... work ... -> deactivate() -> shutdown()

``configure`` loads weights and checks settings; ``activate`` opens devices (connects
the robot, starts the camera); ``deactivate`` closes them; ``shutdown`` frees the rest.
Long work lives on these objects, never in hooks.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Protocol, runtime_checkable

from mlmd.model import (
    ActionSequence,
    Demo,
    DetectedScene,
    ExecutionReport,
    JobRequest,
    ObservedDemo,
    Plan,
    Prompt,
    SceneCapture,
    TaskLabel,
)

if TYPE_CHECKING:
    from mlmd.config import CellConfig


class StageError(Exception):
    """A stage cannot go on with this job; the message is the job's failure reason."""


class NeedsOperator(Exception):
    """A stage cannot decide alone and holds the job for the operator (confirm or override)."""


@dataclass(frozen=True)
class ComponentContext:
    """What a factory gets: the whole cell, this component's own settings, and where to
    keep files (``data_dir``: weights caches, recordings; under the state directory)."""

    cell: CellConfig
    settings: Mapping[str, object]
    data_dir: Path
    name: str


class Component:
    """Base class with a no-op lifecycle; components override what they need."""

    def configure(self) -> None:
        """Load weights, validate settings. Raise ``mlmd.config.ConfigError`` on bad settings."""

    def activate(self) -> None:
        """Open devices and connections."""

    def deactivate(self) -> None:
        """Close devices and connections; must be safe to call twice."""

    def shutdown(self) -> None:
        """Free everything else."""


@runtime_checkable
class DemoSource(Protocol):
    """Gives the demonstration video of a job: from its folder, or recorded by a camera."""

    def get_demo(self, job: JobRequest) -> Demo: ...


@runtime_checkable
class SceneSource(Protocol):
    """Gives an RGB-D capture of the current scene, with intrinsics and camera pose.

    ``capture`` (and the detector's ``detect``) may be called on the runner's lookahead
    thread while the classifier runs on another (``jobs.detect_beside_classify``); a camera
    driver that must be called from one thread only needs that setting false.
    """

    def capture(self, job: JobRequest) -> SceneCapture: ...


@runtime_checkable
class DemoClassifier(Protocol):
    """Classifies a demo into a video type and so a task (the paper's VCM).

    A classifier that also reads the demo's START and END as the detector saw them says so
    with ``reads_demo_objects = True`` (an attribute or property). The runner then calls
    ``classify(demo, job, observed=...)``, where ``observed`` is a function returning the
    demo's :class:`~mlmd.model.ObservedDemo` (START and END detected, PAUSE frames
    unread), or None when they could not be detected; DETECT detects them beside CLASSIFY,
    so the function may wait for them, and a classifier calls it after its own work. Where
    they are not being detected (``jobs.detect_beside_classify`` false) no ``observed`` is
    given, and the classifier classifies without them.
    """

    def classify(self, demo: Demo, job: JobRequest) -> TaskLabel: ...


@runtime_checkable
class Detector(Protocol):
    """Finds objects in a capture, with classes, categories, heights and base-frame
    positions (the paper's ODM).

    A detector whose ``detect`` may run in several threads at once says so with a class
    attribute ``thread_safe = True``; the runner then detects a job's scene capture and
    its demo's key frames side by side. Without it, one at a time.

    A detector may instead offer its own way of detecting several captures at once: a
    method ``detections()`` returning an object with ``submit(capture)`` (something with
    ``result() -> DetectedScene``) and ``map(captures) -> list[DetectedScene]``, or None
    when it has none now. The runner uses it when offered, and leaves it running. The
    ``opencv`` detector's are worker processes (:mod:`mlmd_plugins.detectors.workers`):
    its time is half Python, which threads cannot share.
    """

    def detect(self, capture: SceneCapture) -> DetectedScene: ...


@runtime_checkable
class TaskTemplate(Protocol):
    """One task of the paper: its number, video type, template and goal.

    ``fill`` builds the prompt from the detected scene and the observed demo (raising
    ``StageError`` when it cannot be filled, ``NeedsOperator`` when it is ambiguous);
    ``goal_reached`` decides success from the final object poses.

    Optional attribute ``reads_pauses`` (default True): False says that ``fill`` reads only
    the demo's START and END key frames, so the runner skips detecting the PAUSE frames
    (each one is a detector call, the largest share of DETECT). Predictors may say the same.
    """

    task: int
    video_type: str
    template: str

    def fill(self, observed: ObservedDemo, scene: DetectedScene, job: JobRequest) -> Prompt: ...

    def goal_reached(self, prompt: Prompt, scene: DetectedScene, report: ExecutionReport) -> bool: ...


@runtime_checkable
class ActionPredictor(Protocol):
    """Reads a prompt grounded in the detected scene and predicts pick-and-place steps."""

    def predict(self, prompt: Prompt, scene: DetectedScene, observed: ObservedDemo) -> ActionSequence: ...


@runtime_checkable
class MotionPlanner(Protocol):
    """Turns pick-and-place steps into checked, time-parameterised robot motion."""

    def plan(self, actions: ActionSequence, scene: DetectedScene) -> Plan: ...


@runtime_checkable
class RobotBackend(Protocol):
    """Executes a plan on a robot (real or simulated).

    ``stop`` may be called from another thread at any time and must bring the robot to
    a safe stop at once; ``execute`` then returns a report with ``completed=False``.
    """

    def execute(self, plan: Plan, scene: DetectedScene) -> ExecutionReport: ...

    def stop(self) -> None: ...


Factory = Callable[[ComponentContext], object]

#: Each kind of component: the cell-config stage key, and the protocol it implements.
KINDS: Mapping[str, type] = {
    "demo_source": DemoSource,
    "scene_source": SceneSource,
    "classifier": DemoClassifier,
    "detector": Detector,
    "predictor": ActionPredictor,
    "planner": MotionPlanner,
    "backend": RobotBackend,
}
