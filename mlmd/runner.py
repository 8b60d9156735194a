"""The stages of a job: one call to :meth:`JobRunner.step` runs the stage of the job's
current state and journals the transition that follows.

Order of effects in a step, so that a crash at any point loses nothing:

1. the stage runs and its output is saved to the job's record (atomic rename);
2. the transition is journaled (committed);
3. only then does the job stand in its next state.

A crash between 1 and 2 re-runs the stage on restart; between 2 and 3 nothing is lost.
EXECUTE is the exception that must never be repeated blindly: a job found in EXECUTE on
restart is marked INTERRUPTED (:meth:`JobRunner.recover`) and waits for an operator.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import structlog

from mlmd.choice import choose_task
from mlmd.components import NeedsOperator, StageError
from mlmd.config import CellConfig
from mlmd.jobfiles import JobStore, request_from_record
from mlmd.journal import Journal, StaleTransition
from mlmd.machine import HOLDING, TERMINAL, Outcome, State, TransitionError, operator_outcome
from mlmd.model import (
    Demo,
    DetectedScene,
    JobRequest,
    KeyFrame,
    KeyFrameKind,
    ObservedDemo,
    Prompt,
    SceneCapture,
    TaskLabel,
    video_type_of_task,
)
from mlmd.plugins import Plugins
from mlmd.prompting import check_prompt, token_text, write_prompt_record

log = structlog.get_logger("mlmd.runner")

#: The stage keys each working state uses, in the order a job meets them.
STAGE_KINDS: Mapping[State, tuple[str, ...]] = {
    State.AWAIT_DEMO: ("demo_source",),
    State.CLASSIFY: ("classifier",),
    State.DETECT: ("scene_source", "detector"),
    State.PROMPT: (),
    State.PLAN: ("predictor", "planner"),
    State.EXECUTE: ("backend",),
}


#: The record name of the observed demo (key frames and their objects), saved in DETECT.
OBSERVED = "OBSERVED"
#: at most this many captures of one job are detected at once
MAX_DETECT_THREADS = 4


def observe_demo(
    demo: Demo,
    detector: Any,
    capture: SceneCapture,
    pauses: bool = True,
    pool: Detections | None = None,
    meanwhile: Callable[[], None] | None = None,
) -> ObservedDemo:
    """Find the demo's key frames and detect objects in each, through the cell camera;
    with ``pauses`` False only START and END are detected and the PAUSE frames are kept
    unread, for :func:`read_pauses` should a reader of them be tried. With a ``pool`` the
    key frames are detected in it, concurrently, and ``meanwhile`` is called while they are.

    Demo frames carry no depth: they are handed to the detector with an all-zero depth
    image, so their objects are located on the table plane.
    """
    from mlmd.keyframes import find_key_frames

    k = capture.intrinsics
    if (demo.width, demo.height) != (k.width, k.height):
        raise StageError(
            f"{demo.video}: the demo is {demo.width}x{demo.height} but the cell camera is "
            f"{k.width}x{k.height}; demos must be recorded by the cell camera"
        )
    found = [KeyFrame(m.index, m.time_s, m.kind, m.rgb, ()) for m in find_key_frames(demo.video)]
    unread = tuple(f for f in found if not pauses and f.kind == KeyFrameKind.PAUSE)
    wanted = [f for f in found if pauses or f.kind != KeyFrameKind.PAUSE]
    return ObservedDemo(demo, _detected(wanted, detector, capture, pool, meanwhile), unread)


def read_pauses(
    observed: ObservedDemo, detector: Any, capture: SceneCapture, pool: Detections | None = None
) -> ObservedDemo:
    """``observed`` with its unread PAUSE frames detected, in time order among the rest."""
    if not observed.unread:
        return observed
    frames = (*observed.key_frames, *_detected(_pictured(observed), detector, capture, pool))
    return ObservedDemo(observed.demo, tuple(sorted(frames, key=lambda f: f.index)))


def for_record(observed: ObservedDemo) -> ObservedDemo:
    """``observed`` as a job's record keeps it: its unread PAUSE frames without their
    images, which :func:`read_pauses` takes from the demo again should a reader of pauses
    be tried (a dim demo has up to nine, 1.2 MB each at 640 px, written and fsynced for
    nothing in most jobs)."""
    if all(f.image is None for f in observed.unread):
        return observed
    return replace(observed, unread=tuple(replace(f, image=None) for f in observed.unread))


def _pictured(observed: ObservedDemo) -> tuple[KeyFrame, ...]:
    """The unread frames with their images: where the record left them out, the demo's
    samples at their indices, decoded again (or taken from the decode a job keeps)."""
    if all(f.image is not None for f in observed.unread):
        return observed.unread
    from mlmd.video import decode

    decoded = decode(observed.demo.video)
    return tuple(
        f if f.image is not None else replace(f, image=decoded.rgb(decoded.indices.index(f.index)))
        for f in observed.unread
    )


def _detected(
    frames: Sequence[KeyFrame],
    detector: Any,
    capture: SceneCapture,
    pool: Detections | None,
    meanwhile: Callable[[], None] | None = None,
) -> tuple[KeyFrame, ...]:
    """Key frames with the objects the detector finds in each, seen through the cell camera
    with no depth (so located on the table plane); ``meanwhile`` is called once they are
    under way in the ``pool`` (without one, before they are detected here)."""
    k = capture.intrinsics
    no_depth = np.zeros((k.height, k.width), np.uint16)
    views = [SceneCapture(f.image, no_depth, k, capture.camera_pose, capture.captured_at) for f in frames]
    pending = [pool.submit(v) for v in views] if pool is not None else []
    if meanwhile is not None:
        meanwhile()
    scenes = [p.result() for p in pending] if pool is not None else [detector.detect(v) for v in views]
    return tuple(replace(f, objects=sc.objects) for f, sc in zip(frames, scenes, strict=True))


class Detections(Protocol):
    """Somewhere several captures are detected at once: the detector's own (its
    ``detections()``, e.g. worker processes) or the runner's threads."""

    def submit(self, capture: SceneCapture) -> Any:
        """Start detecting ``capture``; what it returns has ``result() -> DetectedScene``."""

    def map(self, captures: Sequence[SceneCapture]) -> list[DetectedScene]:
        """Every capture detected, in the order given."""


class ThreadDetections:
    """:class:`Detections` on threads of this process, for a ``thread_safe`` detector."""

    def __init__(self, detector: Any, threads: int) -> None:
        self.detector = detector
        self.executor = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="detect")

    def submit(self, capture: SceneCapture) -> Future[DetectedScene]:
        return self.executor.submit(self.detector.detect, capture)

    def map(self, captures: Sequence[SceneCapture]) -> list[DetectedScene]:
        return list(self.executor.map(self.detector.detect, captures))

    def shutdown(self) -> None:
        self.executor.shutdown()


def detection_pool(detector: Any) -> ThreadDetections | None:
    """Threads for detecting a job's captures at once, when the detector allows it
    (``thread_safe = True``) and the machine has more than one core."""
    cores = os.cpu_count() or 1
    if not getattr(detector, "thread_safe", False) or cores < 2:
        return None
    return ThreadDetections(detector, min(cores, MAX_DETECT_THREADS))


def reads_pauses(reader: Any) -> bool:
    """Whether a task template or predictor reads a demo's PAUSE frames (unless it says
    ``reads_pauses = False``, it does)."""
    return bool(getattr(reader, "reads_pauses", True))


@contextmanager
def detecting(detector: Any) -> Iterator[Detections | None]:
    """Where the captures of one stage are detected at once: the detector's own
    ``detections()`` when it offers them (it keeps them), else a :func:`detection_pool`,
    shut down after the stage."""
    own = getattr(detector, "detections", lambda: None)()
    if own is not None:
        yield own
        return
    pool = detection_pool(detector)
    try:
        yield pool
    finally:
        if pool is not None:
            pool.shutdown()


class MissingStage(Exception):
    """The cell has no component for a stage (only where stages may be missing)."""


@dataclass(frozen=True)
class StepResult:
    """What one stage produced: its outcome, the reason or summary, and journal data."""

    outcome: Outcome
    detail: str = ""
    data: Mapping[str, Any] | None = None


class JobRunner:
    """Runs the stages of jobs with the cell's components and records every transition."""

    def __init__(
        self,
        cell: CellConfig,
        plugins: Plugins,
        journal: Journal,
        store: JobStore,
        components: Mapping[str, Any],
        keepalive: Callable[[], None] = lambda: None,
    ) -> None:
        self.cell = cell
        self.plugins = plugins
        self.journal = journal
        self.store = store
        self.components = dict(components)
        self.keepalive = keepalive
        self._cancelled: set[str] = set()
        self._executing: str | None = None
        #: DETECT's label-free work, started beside CLASSIFY (see _observe_early)
        self._lookahead: ThreadPoolExecutor | None = None
        self._early: dict[str, Future[tuple[DetectedScene, ObservedDemo]]] = {}
        #: START and END of each early observation, as soon as they are detected
        self._early_seen: dict[str, Future[ObservedDemo]] = {}
        #: the prompt records being written beside EXECUTE (see _plan)
        self._records: dict[str, Future[None]] = {}
        self._lock = threading.Lock()
        #: set by the daemon on SIGTERM: an execution stopped now is interrupted, not failed
        self.shutting_down = False

    # ----------------------------------------------------------------- helpers

    def request(self, job_id: str) -> JobRequest:
        record = self.journal.get(job_id)
        return request_from_record(job_id, self.store.input_folder(job_id), record.request, record.origin)

    def component(self, kind: str) -> Any:
        if kind not in self.components:
            raise MissingStage(f"no {kind} component in this cell")
        return self.components[kind]

    def _notify(self, name: str, **kwargs: Any) -> None:
        try:
            getattr(self.plugins.hook, name)(**kwargs)
        except Exception:  # an observer must never fail a job
            log.exception("observer_failed", hook=name)

    # ----------------------------------------------------------------- stepping

    def step(self, job_id: str) -> State:
        """Run the stage of the job's current state once; return the state it is in now."""
        record = self.journal.get(job_id)
        state = record.state
        if state in TERMINAL or state in HOLDING:
            return state
        job = self.request(job_id)
        with structlog.contextvars.bound_contextvars(job_id=job_id, state=str(state)):
            if job_id in self._cancelled:
                return self._transition(job, state, StepResult(Outcome.CANCEL, "cancelled by the operator"))
            self._notify("before_state", job=job, state=state)
            started = time.perf_counter()
            try:
                result = STAGES[state](self, job)
            except MissingStage:
                raise
            except (StageError, NeedsOperator) as exc:
                result = StepResult(Outcome.FAIL, str(exc))
            except Exception as exc:  # a plugin bug fails the job, never the daemon
                log.exception("stage_crashed")
                self._notify("state_error", job=job, state=state, error=exc)
                result = StepResult(Outcome.FAIL, f"{state} crashed: {type(exc).__name__}: {exc}")
            if job_id in self._cancelled:  # the operator's cancel wins over the stage's result
                result = StepResult(Outcome.CANCEL, "cancelled by the operator")
            elapsed = time.perf_counter() - started
            data = {"elapsed_s": round(elapsed, 4), **(result.data or {})}
            result = replace(result, data=data)
            log.info(
                "stage_done", outcome=str(result.outcome), elapsed_s=data["elapsed_s"], detail=result.detail
            )
            return self._transition(job, state, result)

    def _transition(self, job: JobRequest, state: State, result: StepResult) -> State:
        new = self.journal.transition(job.job_id, state, result.outcome, result.detail, result.data)
        self._early_seen.pop(job.job_id, None)  # CLASSIFY's alone
        if new != State.DETECT:
            self._early.pop(job.job_id, None)  # not going on to DETECT: its early work is dropped
        if new in TERMINAL:
            self._cancelled.discard(job.job_id)
            self._records.pop(job.job_id, None)  # a job cancelled before EXECUTE waits for nothing
        self._notify("after_state", job=job, state=state, outcome=result.outcome, detail=result.detail)
        return new

    def run_through(self, job_id: str, last: State) -> State:
        """Step a job until it has left ``last`` (or rests earlier): for benchmarks that
        measure the stages up to one of them."""
        order = list(STAGE_KINDS)
        state = self.journal.get(job_id).state
        while state in order and order.index(state) <= order.index(last):
            state = self.step(job_id)
        return state

    def run_to_rest(self, job_id: str) -> State:
        """Step a job until it is terminal or holding for the operator."""
        state = self.journal.get(job_id).state
        while state not in TERMINAL and state not in HOLDING:
            state = self.step(job_id)
        return state

    # ----------------------------------------------------------------- operator

    def operator(self, job_id: str, action: str, task: int | None = None, reason: str = "") -> State:
        """Apply an operator's confirm, override, reject or cancel to a job.

        A holding job moves at once. A working job is cancelled at its next stage
        boundary, or at once when executing (the backend is stopped).
        """
        record = self.journal.get(job_id)
        state = record.state
        if state in TERMINAL:
            raise TransitionError(f"job {job_id} is already {state}")
        if action == "cancel" and state not in HOLDING:
            with self._lock:
                self._cancelled.add(job_id)
                if self._executing == job_id:
                    self.component("backend").stop()
            return state
        outcome = operator_outcome(state, action)
        data: dict[str, Any] = {"by": "operator"}
        if outcome == Outcome.OVERRIDE:
            if task is None or task not in self.plugins.task_templates():
                known = sorted(self.plugins.task_templates())
                raise TransitionError(
                    f"override needs a task among the registered ones {known}, got {task!r}"
                )
            label = self._chosen_label(task, "operator")
            self.store.save_stage(job_id, State.CLASSIFY, label)
            data["task"] = task
        elif outcome == Outcome.CONFIRM and state == State.CONFIRM_TASK:
            label = self.store.load_stage(job_id, State.CLASSIFY)
            self.store.save_stage(job_id, State.CLASSIFY, replace(label, decided_by="operator"))
        detail = reason or f"operator: {action}"
        try:
            return self.journal.transition(job_id, state, outcome, detail, data)
        except StaleTransition as exc:
            raise TransitionError(str(exc)) from None

    def recover(self) -> list[str]:
        """After a restart: mark jobs found mid-execution INTERRUPTED; return their ids."""
        interrupted = []
        for record in self.journal.unfinished():
            if record.state == State.EXECUTE:
                self.journal.transition(
                    record.id,
                    State.EXECUTE,
                    Outcome.CRASH,
                    "the daemon stopped while this job was executing; the robot may have moved. "
                    "Confirm to detect and plan afresh, or reject.",
                )
                interrupted.append(record.id)
        return interrupted

    def stop_robot(self) -> None:
        """Bring the robot to a safe stop now (SIGTERM, shutdown)."""
        backend = self.components.get("backend")
        if backend is not None:
            backend.stop()

    # ----------------------------------------------------------------- the stages

    def _await_demo(self, job: JobRequest) -> StepResult:
        demo = self.component("demo_source").get_demo(job)
        self.store.save_stage(job.job_id, State.AWAIT_DEMO, demo)
        return StepResult(
            Outcome.OK, f"demo {demo.video.name}: {demo.frame_count} frames at {demo.fps:g} fps"
        )

    def _classify(self, job: JobRequest) -> StepResult:
        self._observe_early(job)
        templates = self.plugins.task_templates()
        if job.task_override is not None:
            if job.task_override not in templates:
                raise StageError(
                    f"job.yaml: task: {job.task_override} has no task template; "
                    f"registered: {sorted(templates)}"
                )
            label, read = self._chosen_label(job.task_override, "job"), {}
        else:
            label, read = self._label_of_demo(job)
        if templates and label.task not in templates:
            raise StageError(f"task {label.task} has no task template; registered: {sorted(templates)}")
        self.store.save_stage(job.job_id, State.CLASSIFY, label)
        data = {"task": label.task, "video_type": label.video_type, "confidence": round(label.confidence, 4)}
        data.update(read)
        # an unsure label is settled at PROMPT, once the templates have read the demo
        said = f"{label.video_type}, {label.decided_by}, {label.confidence:.0%}"
        return StepResult(Outcome.OK, f"task {label.task} ({said})", data)

    def _label_of_demo(self, job: JobRequest) -> tuple[TaskLabel, dict[str, str]]:
        """The classifier's label of the job's demo, and for the journal, where the
        classifier was offered the demo's objects, whether it read them (``demo_objects``:
        read, not detected, or not asked for)."""
        demo = self.store.load_stage(job.job_id, State.AWAIT_DEMO)
        classifier = self.component("classifier")
        read: list[ObservedDemo | None] = []
        offered = self._demo_objects_for(classifier, job, read)
        label = classifier.classify(demo, job, **offered)
        if not offered:
            return label, {}
        said = "not asked for" if not read else "read" if read[0] is not None else "not detected"
        return label, {"demo_objects": said}

    def _demo_objects_for(
        self, classifier: Any, job: JobRequest, read: list[ObservedDemo | None]
    ) -> dict[str, Any]:
        """``classify``'s ``observed`` for a classifier that reads the demo's objects
        (:class:`mlmd.components.DemoClassifier`) while they are detected beside it: the
        early observation's, waited for when called, and kept in ``read``. Its failure is
        DETECT's to report, so the classifier is given None and classifies without them."""
        seen = self._early_seen.pop(job.job_id, None)
        if seen is None or not getattr(classifier, "reads_demo_objects", False):
            return {}

        def observed() -> ObservedDemo | None:
            try:
                result = seen.result()
            except Exception:
                result = None
            read.append(result)
            return result

        return {"observed": observed}

    def _chosen_label(self, task: int, by: str) -> TaskLabel:
        """The label of a task chosen by the job or the operator, not by the classifier."""
        template = self.plugins.task_templates().get(task)
        video_type = template.video_type if template is not None else video_type_of_task(task)
        return TaskLabel(task, video_type, {video_type: 1.0}, by)

    def _detect(self, job: JobRequest) -> StepResult:
        early = self._early.pop(job.job_id, None)
        if early is not None:
            scene, observed = early.result()  # saved already, beside CLASSIFY
            saved = observed
        else:
            scene, observed = self._observe(job)
            self._save_scene(job, scene)
            saved = None
        if self._pauses_read(job):
            observed = self._read_pauses(observed, scene)
        if observed is not saved:  # each save once: what DETECT detected, pauses included
            self._save_observed(job, observed)
        names = ", ".join(o.class_name for o in scene.objects) or "nothing"
        frames = len(observed.key_frames)
        data = {"objects": len(scene.objects), "key_frames": frames, "beside_classify": early is not None}
        beside = " (begun beside CLASSIFY)" if early is not None else ""
        detail = f"{len(scene.objects)} objects: {names}; {frames} key frames{beside}"
        return StepResult(Outcome.OK, detail, data)

    def _observe(
        self, job: JobRequest, on_scene: Callable[[DetectedScene], None] | None = None
    ) -> tuple[DetectedScene, ObservedDemo]:
        """DETECT's work that needs no task label: the scene captured and detected, the
        demo's key frames found and START and END detected (PAUSE frames kept unread).
        ``on_scene`` is given the scene while START and END are still being detected."""
        capture = self.component("scene_source").capture(job)
        detector = self.component("detector")
        demo = self.store.load_stage(job.job_id, State.AWAIT_DEMO)
        scenes: list[DetectedScene] = []

        def scene_ready() -> None:
            scenes.append(scene_job.result() if scene_job is not None else detector.detect(capture))
            if on_scene is not None:
                on_scene(scenes[0])

        with detecting(detector) as pool:
            # the scene and the demo's key frames are independent captures: side by side
            scene_job = pool.submit(capture) if pool is not None else None
            observed = observe_demo(demo, detector, capture, False, pool, scene_ready)
        return scenes[0], observed

    def _save_scene(self, job: JobRequest, scene: DetectedScene) -> None:
        self.store.save_stage(job.job_id, State.DETECT, scene)

    def _save_observed(self, job: JobRequest, observed: ObservedDemo) -> None:
        self.store.save_stage(job.job_id, OBSERVED, for_record(observed))

    def _observe_early(self, job: JobRequest) -> None:
        """Start :meth:`_observe` on the lookahead thread, for DETECT to collect: the
        classifier spends most of its time in one core's work (decoding is split in two,
        the network gains little from a second thread), the detector uses the other.
        Its results are saved there too, where their writes (fsyncs of some 10 MB: key
        frames and the scene) wait beside CLASSIFY rather than in DETECT; they stand in
        the job's record from then on, and DETECT, which alone moves the job on, saves
        them again when it detects afresh (a restart, a job held at CLASSIFY)."""
        if not self.cell.jobs.detect_beside_classify:
            return
        if any(kind not in self.components for kind in STAGE_KINDS[State.DETECT]):
            return  # DETECT reports the missing component itself
        seen: Future[ObservedDemo] = Future()
        self._early_seen[job.job_id] = seen
        self._early[job.job_id] = self._beside(self._observe_and_save, job, seen)

    def _observe_and_save(
        self, job: JobRequest, seen: Future[ObservedDemo]
    ) -> tuple[DetectedScene, ObservedDemo]:
        """:meth:`_observe`, saved; ``seen`` is given START and END as soon as they are
        detected, before their save (a classifier reading them waits on it)."""
        try:
            # the scene is written while START and END are detected, not after them
            scene, observed = self._observe(job, lambda scene: self._save_scene(job, scene))
        except BaseException as exc:
            seen.set_exception(exc)
            raise
        seen.set_result(observed)
        self._save_observed(job, observed)
        return scene, observed

    def _beside(self, work: Callable[..., Any], *args: Any) -> Future:
        """Run ``work(*args)`` on the lookahead thread, beside the job's own."""
        if self._lookahead is None:
            self._lookahead = ThreadPoolExecutor(max_workers=1, thread_name_prefix="lookahead")
        return self._lookahead.submit(work, *args)

    def _pauses_read(self, job: JobRequest) -> bool:
        """Whether the labelled task's template or the predictor reads the demo's PAUSE
        frames (unless both say they do not, they are detected with START and END; for
        another template they are detected when it is tried)."""
        label: TaskLabel = self.store.load_stage(job.job_id, State.CLASSIFY)
        readers = [self.plugins.task_templates().get(label.task), self.components.get("predictor")]
        return any(reads_pauses(r) for r in readers if r is not None)

    def _with_pauses(self, job: JobRequest, observed: ObservedDemo, scene: DetectedScene) -> ObservedDemo:
        """``observed`` with its PAUSE frames detected (and so stored), for a reader of them."""
        read = self._read_pauses(observed, scene)
        if read is not observed:
            self._save_observed(job, read)
        return read

    def _read_pauses(self, observed: ObservedDemo, scene: DetectedScene) -> ObservedDemo:
        """``observed`` with its PAUSE frames detected, in the scene's camera."""
        if not observed.unread:
            return observed
        detector = self.component("detector")
        with detecting(detector) as pool:
            return read_pauses(observed, detector, scene.capture, pool)

    def _prompt(self, job: JobRequest) -> StepResult:
        label: TaskLabel = self.store.load_stage(job.job_id, State.CLASSIFY)
        templates = self.plugins.task_templates()
        if label.task not in templates:
            raise MissingStage(f"no task template for task {label.task}")
        observed = self.store.load_stage(job.job_id, OBSERVED)
        scene = self.store.load_stage(job.job_id, State.DETECT)

        def fill(task: int) -> Prompt:
            nonlocal observed
            if reads_pauses(templates[task]):
                observed = self._with_pauses(job, observed, scene)
            prompt = templates[task].fill(observed, scene, job)
            problems = check_prompt(prompt)
            if problems:
                raise StageError(f"task {task}'s template made a malformed prompt: " + "; ".join(problems))
            return prompt

        if label.decided_by != "classifier":
            prompt = fill(label.task)
        else:
            threshold = self.cell.jobs.min_task_confidence
            choice = choose_task(label, job, fill, templates, threshold)
            prompt = choice.prompt
            sure = choice.sure(threshold)
            if choice.task != label.task:
                # the job's task is now the templates' reading (an unsure one, for confirming)
                decided = "demo" if sure else "classifier"
                label = replace(label, task=choice.task, video_type=choice.video_type, decided_by=decided)
                self.store.save_stage(job.job_id, State.CLASSIFY, label)
            if not sure:
                refused = "".join(f"; task {t} does not read it ({why})" for t, why in choice.refused.items())
                said = (
                    f"reads the demo; with the classifier's {choice.classifier_p:.1%} that is "
                    f"{choice.confidence:.0%}, below the cell's {threshold:.0%}"
                )
                return StepResult(
                    Outcome.UNSURE,
                    f"task {choice.task} ({choice.video_type}) {said}{refused}: confirm or override",
                    {"task": choice.task, "confidence": round(choice.confidence, 4)},
                )
        self.store.save_stage(job.job_id, State.PROMPT, prompt)
        return StepResult(
            Outcome.OK, token_text(prompt), {"prompt": str(self._prompt_record(job) / "prompt.png")}
        )

    def _prompt_record(self, job: JobRequest) -> Path:
        return self.store.folder(job.job_id) / "prompt"

    def _write_prompt_record(self, job: JobRequest) -> None:
        """The operator's record of the job's prompt (its JSON and pictures)."""
        try:
            write_prompt_record(self.store.load_stage(job.job_id, State.PROMPT), self._prompt_record(job))
        except OSError as exc:
            raise StageError(f"the prompt record could not be written: {exc}") from exc

    def _plan(self, job: JobRequest) -> StepResult:
        """Plan the motion, then the prompt record: a job that stops here (failed, or held
        for the operator, who reads it) leaves PLAN with its record written; one going on
        to EXECUTE has it written beside the motion, for EXECUTE to collect. Writing it
        beside PLAN instead cost PLAN its second core's share of the interpreter (pydrake
        holds the GIL in its calls)."""
        try:
            result = self._plan_motion(job)
        except Exception:
            self._record_quietly(job)
            raise
        if result.outcome == Outcome.OK:
            self._records[job.job_id] = self._beside(self._write_prompt_record, job)
        else:
            self._write_prompt_record(job)
        return result

    def _record_quietly(self, job: JobRequest) -> None:
        """The prompt record of a job failing for another reason, which stays its reason."""
        try:
            self._write_prompt_record(job)
        except StageError:
            log.exception("prompt_record_failed")

    def _collect_prompt_record(self, job: JobRequest, record: Future[None] | None) -> str:
        """Wait for the prompt record written beside EXECUTE (written here where a restart
        since PLAN lost it); what went wrong with it, or "" (the motion is done by then:
        a record that could not be written is said, not a failed job)."""
        try:
            if record is not None:
                record.result()
            elif not (self._prompt_record(job) / "prompt.png").is_file():
                self._write_prompt_record(job)
        except StageError as exc:
            log.warning("prompt_record_failed", error=str(exc))
            return str(exc)
        return ""

    def _plan_motion(self, job: JobRequest) -> StepResult:
        from mlmd.safety import check_plan

        prompt = self.store.load_stage(job.job_id, State.PROMPT)
        scene = self.store.load_stage(job.job_id, State.DETECT)
        observed = self.store.load_stage(job.job_id, OBSERVED)
        predictor = self.component("predictor")
        if reads_pauses(predictor):
            observed = self._with_pauses(job, observed, scene)
        actions = predictor.predict(prompt, scene, observed)
        plan = self.component("planner").plan(actions, scene)
        violations = check_plan(plan, self.cell)
        if violations:
            raise StageError("the safety gate refused the plan: " + "; ".join(violations))
        self.store.save_stage(job.job_id, "ACTIONS", actions)
        self.store.save_stage(job.job_id, State.PLAN, plan)
        detail = f"{len(plan.steps)} steps, {len(plan.items)} items, {plan.duration:.2f} s of motion"
        data = {"steps": len(plan.steps), "duration_s": round(plan.duration, 3)}
        if self.cell.jobs.confirm_before_execute:
            return StepResult(Outcome.HOLD, detail + "; held for the operator's confirmation", data)
        return StepResult(Outcome.OK, detail, data)

    def _execute(self, job: JobRequest) -> StepResult:
        record = self._records.pop(job.job_id, None)
        try:
            result = self._execute_plan(job)
        finally:
            trouble = self._collect_prompt_record(job, record)
        return replace(result, detail=f"{result.detail}; {trouble}") if trouble else result

    def _execute_plan(self, job: JobRequest) -> StepResult:
        from mlmd.safety import check_plan

        plan = self.store.load_stage(job.job_id, State.PLAN)
        scene = self.store.load_stage(job.job_id, State.DETECT)
        violations = check_plan(plan, self.cell)  # again: the record could have been altered
        if violations:
            raise StageError("the safety gate refused the plan: " + "; ".join(violations))
        report = self._run_backend(job.job_id, plan, scene)
        report = replace(report, artifacts=self.store.keep_artifacts(job.job_id, report.artifacts))
        self.store.save_stage(job.job_id, State.EXECUTE, report)
        data: dict[str, Any] = {"items_executed": report.items_executed, "items_total": report.items_total}
        if not report.completed and self.shutting_down and job.job_id not in self._cancelled:
            return StepResult(
                Outcome.CRASH,
                f"the daemon was stopped during execution after {report.items_executed} of "
                f"{report.items_total} items; the robot was stopped. Confirm to detect and plan afresh.",
                data,
            )
        if not report.completed:
            done = f"{report.items_executed} of {report.items_total}"
            raise StageError(f"execution stopped after {done} items: {report.detail}")
        goal = self._goal(job, report)
        data["goal_reached"] = goal
        verdict = {True: "goal reached", False: "goal NOT reached", None: "goal not observable"}[goal]
        return StepResult(Outcome.OK, f"executed {report.items_executed} items; {verdict}", data)

    def _run_backend(self, job_id: str, plan: Any, scene: Any) -> Any:
        """Execute on a worker thread so the job loop keeps the watchdog fed while the
        robot moves; a backend that overruns the plan's own duration by far is stopped."""
        backend = self.component("backend")
        outcome: dict[str, Any] = {}

        def work() -> None:
            try:
                outcome["report"] = backend.execute(plan, scene)
            except BaseException as exc:
                outcome["error"] = exc

        with self._lock:
            self._executing = job_id
            if job_id in self._cancelled:
                self._executing = None
                raise StageError("cancelled by the operator")
        worker = threading.Thread(target=work, name=f"execute-{job_id}", daemon=True)
        deadline = time.monotonic() + 3 * plan.duration + 30.0
        try:
            worker.start()
            while worker.is_alive():
                worker.join(timeout=0.5)
                self.keepalive()
                if time.monotonic() > deadline:
                    backend.stop()
                    worker.join(timeout=10)
                    raise StageError("the backend overran its deadline and was stopped")
        finally:
            with self._lock:
                self._executing = None
        if "error" in outcome:
            raise outcome["error"]
        return outcome["report"]

    def _goal(self, job: JobRequest, report: Any) -> bool | None:
        if not report.final_poses:
            return None
        label = self.store.load_stage(job.job_id, State.CLASSIFY)
        template = self.plugins.task_templates().get(label.task)
        if template is None:
            return None
        prompt = self.store.load_stage(job.job_id, State.PROMPT)
        scene = self.store.load_stage(job.job_id, State.DETECT)
        return bool(template.goal_reached(prompt, scene, report))


STAGES: Mapping[State, Callable[[JobRunner, JobRequest], StepResult]] = {
    State.AWAIT_DEMO: JobRunner._await_demo,
    State.CLASSIFY: JobRunner._classify,
    State.DETECT: JobRunner._detect,
    State.PROMPT: JobRunner._prompt,
    State.PLAN: JobRunner._plan,
    State.EXECUTE: JobRunner._execute,
}


def build_components(
    cell: CellConfig, plugins: Plugins, data_dir: Any, missing_ok: bool = False, skip: tuple[str, ...] = ()
) -> dict:
    """Build and configure the component of every stage the cell selects.

    With ``missing_ok`` (``mlmd demo``), a stage whose component is not registered is left
    out instead of failing, so the stages that exist can still run. Kinds in ``skip`` are
    not built (a benchmark that gives each job its task needs no classifier).
    """
    from mlmd.config import ConfigError

    built = {}
    for kinds in STAGE_KINDS.values():
        for kind in kinds:
            if kind in skip:
                continue
            try:
                built[kind] = plugins.build(cell, kind, data_dir)
            except ConfigError:
                if not missing_ok or getattr(cell.stages, kind).use in plugins.components(kind):
                    raise
    return built
