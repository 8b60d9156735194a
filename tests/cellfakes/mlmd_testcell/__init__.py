"""A test cell: a complete set of simple components for testing the core and the daemon.

It is installed in tests through the ``mlmd`` entry point (a dist-info folder made by the
test), exactly as a third-party plugin package is. It never ships with the product.

Behaviour is steered by environment variables, so that a daemon process can be started
once with a stage that hangs and restarted without:

* ``MLMD_TEST_SLEEP="CLASSIFY=30,EXECUTE=5"``: seconds each stage's component sleeps;
* ``MLMD_TEST_CONFIDENCE=0.3``: the classifier's top probability;
* ``MLMD_TEST_FAIL=DETECT``: the stage whose component raises a StageError;
* ``MLMD_TEST_LOG=/path``: where the backend appends one line per execution attempt;
* ``MLMD_TEST_MOVE_S=4``: the duration of each of the planner's two moves (default 1 s);
* ``MLMD_TEST_TEMPLATES=0``: register no task templates (to use the real ones);
* ``MLMD_TEST_RUNNER_UP=5``: the classifier gives the rest of its probability to this task;
* ``MLMD_TEST_REFUSE=4``: the templates of these tasks (comma-separated) cannot read the demo.
"""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import numpy as np

from mlmd import hookimpl
from mlmd.components import Component, StageError
from mlmd.model import (
    ActionSequence,
    CameraIntrinsics,
    Category,
    Demo,
    DetectedObject,
    DetectedScene,
    ExecutionReport,
    GripperCommand,
    JobRequest,
    JointTrajectory,
    Move,
    ObservedDemo,
    PickPlace,
    Plan,
    Pose,
    Prompt,
    PromptSegment,
    SceneCapture,
    SegmentKind,
    TaskLabel,
    video_type_of_task,
)


def _sleep_s(stage: str) -> float:
    """The seconds MLMD_TEST_SLEEP gives ``stage`` (0 when it names none)."""
    for item in filter(None, os.environ.get("MLMD_TEST_SLEEP", "").split(",")):
        name, _, seconds = item.partition("=")
        if name == stage:
            return float(seconds)
    return 0.0


def _pause(stage: str) -> None:
    """Sleep as MLMD_TEST_SLEEP says, and fail as MLMD_TEST_FAIL says, for ``stage``."""
    time.sleep(_sleep_s(stage))
    if os.environ.get("MLMD_TEST_FAIL") == stage:
        raise StageError(f"test cell: {stage} told to fail")


SIZE = 32  # the test camera's image size in pixels


def write_video(path: Path, frames: int = 20, fps: float = 10.0) -> None:
    """A real little video: a grey square crossing a dark field, then still."""
    import cv2

    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (SIZE, SIZE))
    for i in range(frames):
        frame = np.full((SIZE, SIZE, 3), 30, np.uint8)
        x = min(i, frames // 2) + 4
        frame[10:18, x : x + 8] = 200
        writer.write(frame)
    writer.release()


class TextDemoSource(Component):
    """Reads ``demo.txt`` from the job folder (a line ``task N``) and makes its video."""

    def get_demo(self, job: JobRequest) -> Demo:
        _pause("AWAIT_DEMO")
        path = job.folder / "demo.txt"
        if not path.exists() and "task" in job.options:  # a job asking for a demo of a task
            path.write_text(f"task {job.options['task']}\n")
        if not path.exists():
            raise StageError(f"{path}: missing")
        video = job.folder / "demo.avi"
        if not video.exists():
            write_video(video)
        return Demo(video=video, fps=10.0, frame_count=20, width=SIZE, height=SIZE)


class BlankScene(Component):
    def capture(self, job: JobRequest) -> SceneCapture:
        return SceneCapture(
            rgb=np.zeros((SIZE, SIZE, 3), np.uint8),
            depth_mm=np.full((SIZE, SIZE), 450, np.uint16),
            intrinsics=CameraIntrinsics(SIZE, SIZE, 24.0, 24.0, SIZE / 2, SIZE / 2),
            camera_pose=Pose((0.4, 0.0, 0.45)),
        )


class TextClassifier(Component):
    """Takes the task from the demo's text; the confidence from MLMD_TEST_CONFIDENCE."""

    def classify(self, demo: Demo, job: JobRequest) -> TaskLabel:
        _pause("CLASSIFY")
        words = (Path(demo.video).parent / "demo.txt").read_text().split()
        task = int(words[1]) if len(words) > 1 and words[0] == "task" else 1
        confidence = float(os.environ.get("MLMD_TEST_CONFIDENCE", "0.95"))
        vt = video_type_of_task(task)
        runner_up = os.environ.get("MLMD_TEST_RUNNER_UP")
        other = video_type_of_task(int(runner_up)) if runner_up else "other"
        probabilities = {vt: confidence, other: 1 - confidence}
        return TaskLabel(task, vt, probabilities)


class OneObjectDetector(Component):
    def detect(self, capture: SceneCapture) -> DetectedScene:
        _pause("DETECT")
        crop = np.zeros((4, 4, 3), np.uint8)
        cube = DetectedObject(
            "square",
            Category.DRAGGED,
            0.9,
            (1, 1, 3, 3),
            (2, 2),
            (0.40, 0.0, 0.025),
            0.025,
            (0.03, 0.03),
            0.0,
            crop,
        )
        box = DetectedObject(
            "white_container",
            Category.BASE,
            0.9,
            (4, 4, 7, 7),
            (5.5, 5.5),
            (0.45, 0.1, 0.0),
            0.0,
            (0.11, 0.11),
            0.0,
            crop,
        )
        return DetectedScene(capture, (cube, box))


class Template:
    """A minimal template for any task number: 'Put the {dragged} into the {base}.'"""

    def __init__(self, task: int) -> None:
        self.task = task
        self.video_type = video_type_of_task(task)
        self.template = "Put the {dragged object} into the {base object}."

    def fill(self, observed: ObservedDemo, scene: DetectedScene, job: JobRequest) -> Prompt:
        _pause("PROMPT")
        if str(self.task) in os.environ.get("MLMD_TEST_REFUSE", "").split(","):
            raise StageError(f"test cell: task {self.task}'s template told to refuse the demo")
        d, b = scene.objects[0], scene.objects[1]
        return Prompt(
            self.task,
            self.template,
            (
                PromptSegment(SegmentKind.TEXT, "Put the "),
                PromptSegment(SegmentKind.OBJECT_IMAGE, image=d.crop, object=d, object_index=0),
                PromptSegment(SegmentKind.TEXT, " into the "),
                PromptSegment(SegmentKind.OBJECT_IMAGE, image=b.crop, object=b, object_index=1),
                PromptSegment(SegmentKind.TEXT, "."),
            ),
        )

    def goal_reached(self, prompt: Prompt, scene: DetectedScene, report: ExecutionReport) -> bool:
        final = report.final_poses.get(0)
        target = scene.objects[1].position
        return final is not None and abs(final.position[0] - target[0]) < 0.02


class StraightPredictor(Component):
    def predict(self, prompt: Prompt, scene: DetectedScene, observed: ObservedDemo) -> ActionSequence:
        d, b = scene.objects[0], scene.objects[1]
        step = PickPlace(0, d.class_name, Pose(d.position), Pose(b.position), b.class_name)
        return ActionSequence(prompt.task, (step,), "test")


class SlowPlanner(Component):
    """A plan of two gentle joint moves (well inside limits and speeds) and gripper I/O."""

    def plan(self, actions: ActionSequence, scene: DetectedScene) -> Plan:
        _pause("PLAN")
        t = np.linspace(0.0, float(os.environ.get("MLMD_TEST_MOVE_S", "1.0")), 11)
        q0 = np.array([0.0, 0.0, 0.0, 0.0, np.pi / 2, 0.0])
        q1 = q0 + np.array([0.2, 0.1, -0.1, 0.0, 0.0, 0.0])
        path = q0 + np.outer(t, q1 - q0)
        tcp = np.tile([0.40, 0.0, 0.30], (len(t), 1))
        there = Move(0, "approach", JointTrajectory(t, path), tcp)
        back = Move(0, "retreat", JointTrajectory(t, path[::-1].copy()), tcp)
        items = (there, GripperCommand(0, True), back, GripperCommand(0, False))
        checks = {
            "collision_free": True,
            "min_clearance_m": 0.05,
            "joint_limits": True,
            "speed_limits": True,
            "workspace": True,
        }
        return Plan(actions.steps, items, "test", checks)


class RecordingBackend(Component):
    """Logs every execution attempt to MLMD_TEST_LOG; sleeps in steps so stop() acts."""

    def __init__(self) -> None:
        self._stop = threading.Event()

    def execute(self, plan: Plan, scene: DetectedScene) -> ExecutionReport:
        self._stop.clear()
        log = os.environ.get("MLMD_TEST_LOG")
        if log:
            with open(log, "a") as f:
                f.write(f"execute {len(plan.items)} {os.getpid()}\n")
        seconds = _sleep_s("EXECUTE")
        done = 0
        for _ in plan.items:
            if self._stop.wait(seconds / max(len(plan.items), 1)):
                return ExecutionReport("recording", False, done, len(plan.items), detail="stopped")
            done += 1
        final = {0: Pose(scene.objects[1].position)}
        return ExecutionReport("recording", True, done, len(plan.items), final)

    def stop(self) -> None:
        self._stop.set()


@hookimpl
def register_demo_sources(register):
    register("test_text", lambda ctx: TextDemoSource())


@hookimpl
def register_scene_sources(register):
    register("test_blank", lambda ctx: BlankScene())


@hookimpl
def register_classifiers(register):
    register("test_text", lambda ctx: TextClassifier())


@hookimpl
def register_detectors(register):
    register("test_one", lambda ctx: OneObjectDetector())


@hookimpl
def register_task_templates(register):
    if os.environ.get("MLMD_TEST_TEMPLATES", "1") == "0":
        return  # a test that uses the real task templates
    for task in range(1, 7):
        register(Template(task))


@hookimpl
def register_predictors(register):
    register("test_straight", lambda ctx: StraightPredictor())


@hookimpl
def register_planners(register):
    register("test_slow", lambda ctx: SlowPlanner())


@hookimpl
def register_backends(register):
    register("test_recording", lambda ctx: RecordingBackend())
