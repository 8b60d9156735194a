"""The opencv detector's worker processes: the same objects as in-process, a lost worker
costs no capture, and the runner detects in them when the detector offers them."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest
from mlmd_plugins.detectors.opencv_detector import OpenCVDetector, auto_workers

from mlmd.components import ComponentContext
from mlmd.config import ConfigError
from mlmd.runner import ThreadDetections, detecting
from tests.test_detect_colour import depthless
from tests.test_detect_opencv import ALL_CLASSES
from tests.test_detect_scenes import draw_scene, sim_cell


def _detector(workers) -> OpenCVDetector:
    d = OpenCVDetector(ComponentContext(sim_cell(), {"workers": workers}, Path("/tmp"), "opencv"))
    d.configure()
    return d


@pytest.fixture(scope="module")
def working():
    """A detector with two worker processes, started once for these tests."""
    d = _detector(2)
    d.activate()
    yield d
    d.deactivate()


def _summary(scene):
    return [(o.class_name, o.category, tuple(o.position), o.yaw, o.score) for o in scene.objects]


def test_workers_find_what_this_process_finds(working) -> None:
    captures = [draw_scene(ALL_CLASSES), depthless(draw_scene(ALL_CLASSES[:5])), draw_scene(ALL_CLASSES[5:])]
    pool = working.detections()
    assert pool is not None
    scenes = pool.map(captures)
    assert [s.capture for s in scenes] == captures  # each scene holds its own capture...
    for capture, scene in zip(captures, scenes, strict=True):  # ...and the objects found here
        assert _summary(scene) == _summary(working.detect(capture))
    assert len(scenes[0].objects) == len(ALL_CLASSES)


def test_a_lost_worker_costs_no_capture(working) -> None:
    pool = working.detections()
    capture = draw_scene(ALL_CLASSES[:4])
    expected = _summary(working.detect(capture))
    # kill every worker: the capture sent to the broken pool is detected in this process
    for pid in list(pool._pool._processes):
        os.kill(pid, signal.SIGKILL)
    assert _summary(pool.submit(capture).result()) == expected
    # and the next capture goes to a new pool of workers
    again = pool.submit(capture)
    assert _summary(again.result()) == expected and pool._pool is not None


def test_a_capture_the_detector_refuses_fails_as_it_would_here(working) -> None:
    import dataclasses

    good = draw_scene(ALL_CLASSES[:2])
    bad = dataclasses.replace(good, rgb=good.rgb[:, :, :2].copy())  # two channels: no colour image
    with pytest.raises(Exception) as here:
        working.detect(bad)
    with pytest.raises(type(here.value)) as there:
        working.detections().submit(bad).result()
    assert str(there.value) == str(here.value)
    # and the worker that raised goes on detecting
    assert _summary(working.detections().submit(good).result()) == _summary(working.detect(good))


def test_the_runner_detects_in_the_detectors_own_workers(working) -> None:
    with detecting(working) as pool:
        assert pool is working.detections()
    assert working.detections() is not None  # the runner does not stop them


def test_no_workers_detects_on_threads_here() -> None:
    d = _detector(0)
    d.activate()
    assert d.detections() is None
    with detecting(d) as pool:  # the runner's own threads (the detector is thread-safe)
        assert isinstance(pool, ThreadDetections) if (os.cpu_count() or 1) >= 2 else pool is None


def test_workers_setting_is_checked_and_auto_is_one_a_core() -> None:
    with pytest.raises(ConfigError, match=r"settings\.workers.*expected a number >= 0, got -1"):
        _detector(-1)
    with pytest.raises(ConfigError, match="workers"):
        _detector("many")
    assert _detector("auto").workers == auto_workers()


@pytest.mark.parametrize(("cores", "workers"), [(None, 0), (1, 0), (2, 2), (4, 4), (16, 4)])
def test_auto_is_one_worker_a_core_but_none_on_one_core(monkeypatch, cores, workers) -> None:
    monkeypatch.setattr(os, "cpu_count", lambda: cores)
    assert auto_workers() == workers


def _script_with_workers(tmp_path: Path, before: str, after: str):
    """Run a script (no ``__main__`` guard) that activates a detector with two workers
    between the lines ``before`` and ``after``; its completed process."""
    import subprocess
    import sys

    script = tmp_path / "script.py"
    script.write_text(
        before + "import os, signal\n"
        "from pathlib import Path\n"
        "from mlmd_plugins.detectors.opencv_detector import OpenCVDetector\n"
        "from mlmd.components import ComponentContext\n"
        "from tests.test_detect_scenes import Prism, draw_scene, sim_cell\n"
        "d = OpenCVDetector(ComponentContext(sim_cell(), {'workers': 2}, Path('/tmp'), 'opencv'))\n"
        "d.configure()\n"
        "d.activate()\n" + after
    )
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}
    return subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120, env=env)


def test_a_script_without_a_main_guard_runs_once_however_many_workers(tmp_path: Path) -> None:
    out = _script_with_workers(
        tmp_path,
        "print('SCRIPT RUN', flush=True)\n",
        "print('FOUND', len(d.detections().map([draw_scene([Prism('square', 0.4, 0.0, 0.3)])])[0].objects))\n"
        "d.deactivate()\n",
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.count("SCRIPT RUN") == 1 and "FOUND 1" in out.stdout


def test_workers_of_a_parent_killed_outright_exit(tmp_path: Path) -> None:
    import time

    out = _script_with_workers(
        tmp_path,
        "",
        "print(' '.join(str(p) for p in d.detections()._pool._processes), flush=True)\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n",
    )
    pids = [int(p) for p in out.stdout.split()]
    assert len(pids) == 2, out.stderr
    deadline = time.monotonic() + 10
    while any(Path(f"/proc/{p}").exists() for p in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(Path(f"/proc/{p}").exists() for p in pids)
