"""Key frames from real little videos: still moments found whatever the frame rate."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from mlmd.keyframes import find_key_frames, shrink, shrink_each, still_runs
from mlmd.model import KeyFrameKind
from mlmd.video import decode


def _video(path: Path, fps: float, script: list[tuple[float, tuple[int, int] | None]]) -> Path:
    """A 160x160 video: a grey table, a red block at the scripted positions, and a
    large moving "hand" (a beige blob) wherever the script says None (moving)."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (160, 160))
    rng = np.random.default_rng(0)
    t, where = 0.0, (30, 30)
    for seconds, spot in script:
        for k in range(round(seconds * fps)):
            frame = np.full((160, 160, 3), 110, np.uint8) + rng.integers(0, 3, (160, 160, 3), dtype=np.uint8)
            if spot is None:
                x = int(20 + 120 * (k / max(1, round(seconds * fps) - 1)))
                cv2.circle(frame, (x, 80), 28, (150, 180, 210), -1)
            else:
                where = spot
            cv2.rectangle(frame, where, (where[0] + 16, where[1] + 16), (30, 30, 200), -1)
            writer.write(frame)
            t += 1 / fps
    writer.release()
    return path


@pytest.mark.parametrize("fps", [15.0, 30.0])
def test_start_pauses_and_end_are_found(tmp_path: Path, fps: float) -> None:
    script = [(0.6, (30, 30)), (0.8, None), (0.8, (100, 30)), (0.8, None), (0.8, (100, 110)), (0.8, None),
              (0.6, (100, 110))]  # fmt: skip
    video = _video(tmp_path / "demo.avi", fps, script)
    moments = find_key_frames(video)
    kinds = [m.kind for m in moments]
    assert kinds == [KeyFrameKind.START, KeyFrameKind.PAUSE, KeyFrameKind.PAUSE, KeyFrameKind.END]
    assert moments[0].index == 0
    assert moments[-1].index == decode(video).frame_count - 1
    times = [m.time_s for m in moments]
    assert 1.4 < times[1] < 2.2 and 3.0 < times[2] < 3.8  # inside the two still stretches
    assert moments[1].rgb.shape == (160, 160, 3)


def test_a_demo_with_no_pause_has_only_start_and_end(tmp_path: Path) -> None:
    video = _video(tmp_path / "demo.avi", 20.0, [(0.5, (30, 30)), (1.5, None), (0.5, (100, 100))])
    assert [m.kind for m in find_key_frames(video)] == [KeyFrameKind.START, KeyFrameKind.END]


def test_still_runs() -> None:
    motion = np.array([0, 0.1, 0.1, 5, 5, 0.1, 0.1, 0.1, 5, 0.1])
    assert still_runs(motion, 1.0, 2) == [(0, 3), (5, 8)]
    assert still_runs(motion, 1.0, 1) == [(0, 3), (5, 8), (9, 10)]


class _CountingDetector:
    """Finds nothing, and counts the frames it was shown."""

    def __init__(self) -> None:
        self.calls = 0

    def detect(self, capture):
        from mlmd.model import DetectedScene

        self.calls += 1
        return DetectedScene(capture, ())


def _one_pause_demo(tmp_path: Path):
    """A 160 px demo of one part carried twice with a pause between (START, PAUSE, END),
    and a capture of the camera that saw it."""
    from mlmd.model import CameraIntrinsics, Demo, Pose, SceneCapture

    script = [(0.6, (30, 30)), (0.8, None), (0.8, (100, 30)), (0.8, None), (0.6, (100, 110))]
    video = _video(tmp_path / "demo.avi", 20.0, script)
    k = CameraIntrinsics(160, 160, 150.0, 150.0, 80.0, 80.0)
    capture = SceneCapture(
        np.zeros((160, 160, 3), np.uint8), np.zeros((160, 160), np.uint16), k, Pose((0.0, 0.0, 0.5))
    )
    decoded = decode(video)
    return Demo(video, decoded.fps, decoded.frame_count, 160, 160), capture


@pytest.mark.parametrize("pauses", [True, False])
def test_pause_frames_are_detected_only_when_something_reads_them(tmp_path: Path, pauses: bool) -> None:
    from mlmd.runner import observe_demo, read_pauses

    demo, capture = _one_pause_demo(tmp_path)
    detector = _CountingDetector()
    observed = observe_demo(demo, detector, capture, pauses)
    kinds = [f.kind for f in observed.key_frames]
    all_kinds = [KeyFrameKind.START, KeyFrameKind.PAUSE, KeyFrameKind.END]
    if pauses:
        assert kinds == all_kinds and detector.calls == 3 and not observed.unread
        return
    assert kinds == [KeyFrameKind.START, KeyFrameKind.END] and detector.calls == 2
    # the pause is kept, undetected, until a reader of pauses is tried
    assert [f.kind for f in observed.unread] == [KeyFrameKind.PAUSE] and observed.unread[0].objects == ()
    read = read_pauses(observed, detector, capture)
    assert [f.kind for f in read.key_frames] == all_kinds and detector.calls == 3 and not read.unread
    assert [f.index for f in read.key_frames] == sorted(f.index for f in read.key_frames)
    assert read_pauses(read, detector, capture) is read and detector.calls == 3  # nothing left to read


def test_a_jobs_record_keeps_unread_pauses_without_images_and_reads_them_alike(tmp_path: Path) -> None:
    from mlmd.runner import for_record, observe_demo, read_pauses
    from mlmd.video import forget_decoded

    demo, capture = _one_pause_demo(tmp_path)
    observed = observe_demo(demo, _CountingDetector(), capture, False)
    record = for_record(observed)
    assert [f.image for f in record.unread] == [None] and record.key_frames == observed.key_frames
    assert for_record(record) is record
    forget_decoded()  # as after a restart: the images come from the demo file again
    again, read = (
        read_pauses(record, _CountingDetector(), capture),
        read_pauses(observed, _CountingDetector(), capture),
    )
    assert [f.index for f in again.key_frames] == [f.index for f in read.key_frames]
    assert all(
        np.array_equal(a.image, b.image) for a, b in zip(again.key_frames, read.key_frames, strict=True)
    )


def test_only_the_tasks_that_read_pauses_say_so() -> None:
    from mlmd_plugins.predictors.grounded import GroundedPredictor
    from mlmd_plugins.predictors.vima import VimaOneShot
    from mlmd_plugins.tasks.templates import ALL_TASKS

    reading = {t.task for t in ALL_TASKS if t.reads_pauses}
    assert reading == {4, 6}  # follow motion's positions and pick-in-order's stops
    assert not GroundedPredictor.reads_pauses and not VimaOneShot.reads_pauses


class _SlowThreadSafeDetector:
    """Records which thread ran each call; each call takes a while, so a pool overlaps them."""

    thread_safe = True

    def __init__(self) -> None:
        self.threads: set[str] = set()
        self.lock = threading.Lock()

    def detect(self, capture):
        from mlmd.model import DetectedScene

        with self.lock:
            self.threads.add(threading.current_thread().name)
        time.sleep(0.05)
        brightest = int(np.argmax(capture.rgb.sum(axis=2)))  # where the blob is: tells frames apart
        return DetectedScene(capture, (brightest,))  # type: ignore[arg-type]


def test_a_thread_safe_detector_reads_the_key_frames_side_by_side_in_order(tmp_path: Path) -> None:
    from mlmd.runner import detection_pool, observe_demo

    demo, capture = _one_pause_demo(tmp_path)
    serial = observe_demo(demo, _CountingDetector(), capture)
    detector = _SlowThreadSafeDetector()
    pool = detection_pool(detector)
    if pool is None:
        pytest.skip("one core: no pool")
    try:
        observed = observe_demo(demo, detector, capture, pool=pool)
    finally:
        pool.shutdown()
    assert [f.index for f in observed.key_frames] == [f.index for f in serial.key_frames]
    marks = [frame.objects[0] for frame in observed.key_frames]
    assert len(set(marks)) == len(marks)  # the frames differ...
    for frame in observed.key_frames:  # ...and each got its own detection back
        assert frame.objects == (int(np.argmax(frame.image.sum(axis=2))),)
    assert len(detector.threads) > 1 and threading.current_thread().name not in detector.threads
    assert detection_pool(_CountingDetector()) is None  # not declared thread-safe: one at a time


class _RecordingPool:
    """A detection pool that detects at once and records what is asked of it, in order."""

    def __init__(self, events: list[str]) -> None:
        self.events, self.detector = events, _CountingDetector()

    def submit(self, capture):
        from concurrent.futures import Future

        self.events.append("submit")
        done: Future = Future()
        done.set_result(self.detector.detect(capture))
        real = done.result
        done.result = lambda *a: (self.events.append("result"), real(*a))[1]  # type: ignore[method-assign]
        return done


def test_meanwhile_runs_once_the_key_frames_are_under_way(tmp_path: Path) -> None:
    from mlmd.runner import observe_demo

    demo, capture = _one_pause_demo(tmp_path)
    events: list[str] = []
    pool = _RecordingPool(events)
    observed = observe_demo(demo, None, capture, False, pool, lambda: events.append("meanwhile"))
    # START and END handed over, then the caller's own work (the scene saved), then waited for
    assert events == ["submit", "submit", "meanwhile", "result", "result"]
    assert len(observed.key_frames) == 2


def test_shrinking_to_several_sizes_down_one_pyramid_gives_each_as_shrunk_alone():
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 256, (640, 640, 3), dtype=np.uint8)
    sizes = (320, 96, 256, 192)
    each = shrink_each(frame, sizes)
    assert sorted(each) == sorted(sizes)
    for size in sizes:
        assert each[size].shape == (size, size, 3)
        assert np.array_equal(each[size], shrink(frame, size))
