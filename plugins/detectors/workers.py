"""Detecting several captures at once in worker processes, each with its own detector.

The classical detector's time is half Python (a frame's few hundred small numpy and
OpenCV calls between the large ones), and Python runs one thread at a time: two key
frames detected on two threads took as long as one after the other (45 ms a frame
either way on two cores), where two processes took 27. So the ``opencv`` detector keeps
worker processes, one a core: each builds its own copy of the detector from the same
component context when it starts, and a capture goes to one and its objects come back
(about 2 MB pickled out, a few kB back).

The workers are spawned (not forked: the daemon has threads) when the detector is
activated and live until it is deactivated. A worker that dies costs no job: its capture
is detected in this process, and the pool is started afresh for the next.
"""

from __future__ import annotations

import importlib.machinery
import multiprocessing
import os
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass

import structlog

from mlmd.components import ComponentContext
from mlmd.model import DetectedObject, DetectedScene, SceneCapture

log = structlog.get_logger("mlmd.detectors.workers")

#: the detector of this worker process (built by :func:`_start`)
_detector = None
#: how often a worker checks that its parent still lives (s)
PARENT_POLL_S = 0.5


def _start(build: Callable[[ComponentContext], object], context: ComponentContext) -> None:
    """A worker's start: its own detector, configured and activated; OpenCV on one thread
    (the workers are one a core already). Ctrl-C at a terminal reaches the whole process
    group: the parent stops the workers, which ignore it. A parent killed outright stops
    nobody, so each worker watches for it to be gone."""
    import signal

    import cv2

    from mlmd.memory import keep_freed_memory

    global _detector
    keep_freed_memory()  # a spawned process starts with the allocator's defaults
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_exit_with, args=(os.getppid(),), name="parent-watch", daemon=True).start()
    cv2.setNumThreads(1)
    detector = build(context)
    detector.configure()
    detector.activate()
    _detector = detector


def _exit_with(parent: int) -> None:
    """Exit this worker once ``parent`` is no longer its parent (it died: ``kill -9``)."""
    while os.getppid() == parent:
        time.sleep(PARENT_POLL_S)
    os._exit(0)


def _objects(capture: SceneCapture) -> tuple[DetectedObject, ...]:
    assert _detector is not None, "the worker did not start"
    return _detector.detect(capture).objects


def _ready() -> None:
    """Nothing: run once per worker at the start, so that each has run :func:`_start`."""


@contextmanager
def _main_not_rerun() -> Iterator[None]:
    """While workers are spawned: a spawned process first runs the parent's main script
    again (multiprocessing's "safe importing of main"), unless that was run as a module.
    The workers need nothing from it, and a script without a ``__main__`` guard (a user's
    own, activating a cell's components) would run itself once more in every worker; so
    the script is presented as a module named ``__main__``, which is not re-run."""
    main = sys.modules["__main__"]
    hidden = getattr(main, "__spec__", None) is None
    if hidden:
        main.__spec__ = importlib.machinery.ModuleSpec("__main__", None)
    try:
        yield
    finally:
        if hidden:
            main.__spec__ = None


@dataclass
class PendingDetection:
    """A capture being detected in a worker; :meth:`result` waits for its scene."""

    capture: SceneCapture
    future: Future
    workers: DetectorWorkers
    pool: ProcessPoolExecutor

    def result(self) -> DetectedScene:
        try:
            objects = self.future.result()
        except BrokenProcessPool:
            objects = self.workers.lost(self.capture, self.pool)
        return DetectedScene(capture=self.capture, objects=objects)


class DetectorWorkers:
    """Worker processes detecting with copies of one detector (see the module docstring).

    ``local`` is the detector of this process: it detects what a lost worker could not.
    """

    def __init__(
        self,
        build: Callable[[ComponentContext], object],
        context: ComponentContext,
        workers: int,
        local: object,
    ) -> None:
        self.build, self.context, self.workers, self.local = build, context, workers, local
        self._lock = threading.Lock()
        self._pool: ProcessPoolExecutor | None = None

    def start(self) -> None:
        """Spawn the workers and wait until each has built its detector (a second or so:
        the first job must not pay it); a worker that cannot start raises here."""
        pool = self._current()
        # one check per worker, submitted together, keeps every worker busy once; a failed
        # start breaks the pool, and its check's result raises
        with _main_not_rerun():  # a submit spawns a worker while none is idle
            checks = [pool.submit(_ready) for _ in range(self.workers)]
        for check in checks:
            check.result()

    def _current(self) -> ProcessPoolExecutor:
        """The pool, spawned first if there is none (at the start, or after a loss)."""
        with self._lock:
            if self._pool is None:
                self._pool = ProcessPoolExecutor(
                    max_workers=self.workers,
                    mp_context=multiprocessing.get_context("spawn"),
                    initializer=_start,
                    initargs=(self.build, self.context),
                )
            return self._pool

    def submit(self, capture: SceneCapture) -> PendingDetection:
        """Start detecting ``capture`` in a free worker."""
        pool = self._current()
        try:
            with _main_not_rerun():
                future = pool.submit(_objects, capture)
        except BrokenProcessPool:
            future = Future()
            future.set_exception(BrokenProcessPool("the detector workers were lost"))
        return PendingDetection(capture, future, self, pool)

    def map(self, captures: Sequence[SceneCapture]) -> list[DetectedScene]:
        """Every capture detected, side by side; in the order given."""
        return [pending.result() for pending in [self.submit(c) for c in captures]]

    def lost(self, capture: SceneCapture, pool: ProcessPoolExecutor) -> tuple[DetectedObject, ...]:
        """A worker of ``pool`` died with ``capture``: detect it here; the next capture
        starts a new pool (only once however many captures the broken one held)."""
        with self._lock:
            if self._pool is pool:
                self._pool = None
                log.warning("detector_worker_lost", workers=self.workers)
        pool.shutdown(wait=False, cancel_futures=True)
        return self.local.detect(capture).objects

    def close(self) -> None:
        """Stop the workers; safe to call twice."""
        with self._lock:
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
