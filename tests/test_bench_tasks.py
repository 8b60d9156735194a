"""``mlmd bench tasks``: judging a simulated run by the synthetic truth, and the command's report."""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from mlmd_plugins.predictors import bench

from mlmd.components import ComponentContext
from mlmd.model import (
    Category,
    Demo,
    DetectedObject,
    DetectedScene,
    JobRequest,
    KeyFrame,
    KeyFrameKind,
    ObservedDemo,
    SceneCapture,
    video_type_of_task,
)
from tests.test_predict_tasks import CELL


@pytest.fixture(scope="module")
def job(tmp_path_factory) -> Path:
    """One rendered task 1 job folder whose scene moved since the demo (seconds to render)."""
    from mlmd_plugins.synthetic.job import write_job_folder

    folder = tmp_path_factory.mktemp("bench") / "jobs" / "bright" / "task1" / "seed0000"
    write_job_folder(folder, 1, 0, "bright", CELL, moved=True)
    return folder


def _detected(o, rgb: np.ndarray) -> DetectedObject:
    """A truth object as a perfect detector would report it (crop from the rendered scene)."""
    x1, y1, x2, y2 = o.box
    base = o.category == "base"
    return DetectedObject(
        o.class_name,
        Category.BASE if base else Category.DRAGGED,
        1.0,
        tuple(map(float, o.box)),
        o.pixel_centre,
        (o.position[0], o.position[1], 0.0 if base else o.position[2]),
        0.0 if base else o.height,
        (0.0, 0.0),
        o.yaw,
        rgb[y1:y2, x1:x2].copy(),
    )


def _inputs(folder: Path):
    from mlmd_plugins.synthetic.truth import GroundTruth

    truth = GroundTruth.load(folder / "ground_truth.json")
    rgb = cv2.cvtColor(cv2.imread(str(folder / "scene_rgb.png")), cv2.COLOR_BGR2RGB)
    k = CELL.camera.intrinsics.intrinsics()
    capture = SceneCapture(rgb, np.zeros(rgb.shape[:2], np.uint16), k, CELL.camera.pose.pose())
    scene = DetectedScene(capture, tuple(_detected(o, rgb) for o in truth.current_scene.objects))

    def frame(view, kind, i):
        flat = tuple(
            DetectedObject(
                **{**_detected(o, rgb).__dict__, "position": (*o.position[:2], 0.0), "height": 0.0}
            )
            for o in view.objects
        )
        return KeyFrame(i, float(i), kind, rgb, flat)

    demo = Demo(folder / "demo.mp4", truth.fps, truth.frame_count, truth.width, truth.height)
    observed = ObservedDemo(
        demo, (frame(truth.demo_initial, KeyFrameKind.START, 0), frame(truth.demo_final, KeyFrameKind.END, 1))
    )
    return truth, scene, observed


def test_a_simulated_run_is_judged_by_the_ground_truth(job: Path) -> None:
    from mlmd_plugins.drake.backend import DrakeSimBackend
    from mlmd_plugins.drake.planner import DrakePlanner
    from mlmd_plugins.predictors.grounded import GroundedPredictor
    from mlmd_plugins.predictors.vima import VimaOneShot
    from mlmd_plugins.synthetic.truth import placement_error, succeeded
    from mlmd_plugins.tasks.templates import SimpleManipulation

    truth, scene, observed = _inputs(job)
    assert truth.scene_moved
    assert len(bench.match_detections(truth, scene)) == len(truth.current_scene.objects)
    prompt = SimpleManipulation().fill(observed, scene, JobRequest("j", job))
    planner = DrakePlanner(ComponentContext(CELL, {}, Path("/tmp/unused"), "drake"))
    backend = DrakeSimBackend(ComponentContext(CELL, {}, Path("/tmp/unused"), "drake_sim"))
    verdicts = {}
    for predictor in (GroundedPredictor, VimaOneShot):
        actions = predictor(ComponentContext(CELL, {}, Path("."), "p")).predict(prompt, scene, observed)
        plan = planner.plan(actions, scene)
        report = backend.execute(plan, scene)
        final, releases = bench.outcome_in_truth(truth, scene, report, plan)
        verdicts[predictor.__name__] = succeeded(truth, final, releases)
        if predictor is GroundedPredictor:
            assert len(releases) == 1
            assert placement_error(truth, final) < 0.01
        else:  # the cup came down where the object was at the demo's start: nothing there now
            assert "found no part" in report.detail and releases == []
    assert verdicts == {"GroundedPredictor": True, "VimaOneShot": False}


def _run_detected_off(job: Path, errors: dict):
    """Task 1 planned and simulated on detections off the truth by ``errors`` (m, by
    category); returns (truth, scene, actions, plan, report)."""
    import dataclasses

    from mlmd_plugins.drake.backend import DrakeSimBackend
    from mlmd_plugins.drake.planner import DrakePlanner
    from mlmd_plugins.predictors.grounded import GroundedPredictor
    from mlmd_plugins.tasks.templates import SimpleManipulation

    truth, exact, observed = _inputs(job)

    def off(o):
        dx, dy = errors[o.category.value]
        return dataclasses.replace(o, position=(o.position[0] + dx, o.position[1] + dy, o.position[2]))

    scene = dataclasses.replace(exact, objects=tuple(off(o) for o in exact.objects))
    prompt = SimpleManipulation().fill(observed, scene, JobRequest("j", job))
    actions = GroundedPredictor(ComponentContext(CELL, {}, Path("."), "p")).predict(prompt, scene, observed)
    plan = DrakePlanner(ComponentContext(CELL, {}, Path("/tmp/unused"), "drake")).plan(actions, scene)
    report = DrakeSimBackend(ComponentContext(CELL, {}, Path("/tmp/unused"), "drake_sim")).execute(
        plan, scene
    )
    return truth, scene, actions, plan, report


def test_a_placement_is_judged_where_the_true_part_lands_not_the_detected_one(job: Path) -> None:
    """The simulation moves the detected part: in the true world the cup holds the true
    part, which lands off the simulated place by its detection error, turned with it; the
    container stays where it truly is."""
    import math

    from mlmd_plugins.synthetic.truth import placement_error

    errors = {"dragged": (0.002, 0.0), "base": (0.0, -0.003)}  # detected off by these (m)
    truth, scene, actions, plan, report = _run_detected_off(job, errors)
    # the cup, 2 mm off the part's centre, seals on the true part
    final, releases = bench.outcome_in_truth(truth, scene, report, plan)
    ids = bench.match_detections(truth, scene)
    (step,) = actions.steps
    part, box = step.object_index, next(i for i, o in enumerate(scene.objects) if o.class_name in step.target)
    # the container, untouched, is where it truly is
    assert final[ids[box]][:2] == pytest.approx(truth.current_scene.by_id(ids[box]).position[:2], abs=1e-9)
    # the part: the simulated place plus its detection error, turned as the part turned
    sim = report.final_poses[part]
    turn = sim.yaw() - scene.objects[part].yaw
    ex, ey = (-e for e in errors["dragged"])  # true less detected
    expected = (
        sim.position[0] + math.cos(turn) * ex - math.sin(turn) * ey,
        sim.position[1] + math.sin(turn) * ex + math.cos(turn) * ey,
    )
    assert final[ids[part]][:2] == pytest.approx(expected, abs=1e-9)
    assert releases == [(ids[part], final[ids[part]])]
    # the EID is the two errors' gap, where the simulation's own frame would give 0
    tx, ty = truth.current_scene.by_id(ids[box]).position[:2]
    assert math.dist(sim.position[:2], scene.objects[box].position[:2]) < 1e-6
    eid = placement_error(truth, final)
    assert eid == pytest.approx(math.dist(expected, (tx, ty)), abs=1e-9) and eid > 0.001


def test_a_grasp_beside_the_true_part_picks_nothing(job: Path) -> None:
    """Detected 22 mm off, further than the part reaches from its centre: the simulation
    moves the detected part, but the real cup comes down beside the true one."""
    import math

    from mlmd_plugins.synthetic.truth import succeeded

    truth, scene, actions, plan, report = _run_detected_off(
        job, {"dragged": (0.022, 0.0), "base": (0.0, 0.0)}
    )
    assert report.completed and len(report.releases) == 1  # the simulation saw nothing wrong
    ids = bench.match_detections(truth, scene)
    index = actions.steps[0].object_index
    part, true = ids[index], truth.current_scene.by_id(ids[index])
    # the simulation moved its part well away from where the true one lies
    assert math.dist(report.final_poses[index].position[:2], true.position[:2]) > 0.03
    final, releases = bench.outcome_in_truth(truth, scene, report, plan)
    assert final[part] == pytest.approx((true.position[0], true.position[1], true.yaw))  # it stayed
    assert releases == [] and not succeeded(truth, final, releases)


def test_the_command_writes_its_report_chart_and_json(job: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    shutil.copytree(job, out / "jobs" / "bright" / "task1" / "seed0000")  # the cache is reused
    parser = argparse.ArgumentParser()
    bench.setup(parser)
    from mlmd.config import shipped_config

    args = parser.parse_args(
        ["--jobs", "1", "--tasks", "1", "--lighting", "bright", "--methods", "vima,mlm_n", "--out", str(out),
         "--json", str(out / "r.json"), "--cell", str(shipped_config()), "--quiet"]
    )  # fmt: skip
    assert bench.run(args) == 0
    data = json.loads((out / "r.json").read_text())
    assert f"--cell {shipped_config()}" in data["meta"]["command"]  # the command reruns it
    for method in ("vima", "mlm_n"):
        cell = data["summary"][method]["bright"]["1"]
        assert cell["jobs"] == 1 and 0.0 <= cell["success_rate"] <= 1.0
        assert cell["held_rate"] == (1.0 if data["jobs"][method][0]["state"] == "CONFIRM_TASK" else 0.0)
        (job_result,) = data["jobs"][method]
        assert job_result["stage_s"]["AWAIT_DEMO"] >= 0.0  # stage times come from the journal
        # the classifier's own label, from CLASSIFY's record, and whether its video type is right
        if job_result["classified_task"] is None:
            assert cell["classifier_right_rate"] is None
        else:
            assert 0.0 <= job_result["classified_confidence"] <= 1.0
            right = video_type_of_task(job_result["classified_task"]) == video_type_of_task(1)
            assert cell["classifier_right_rate"] == float(right)
        if not job_result["success"]:
            assert cell["failures"], "a failed job must say why"
        # only a failed job's state is kept to be read again (each is about 10 MB)
        kept = any(out.glob(f"runs/*/{method}/jobs/{method}-bright-t1-s0000"))
        assert kept == (not job_result["success"])
    for method in ("vima", "mlm_n"):
        whole, (job_result,) = data["overall"][method], data["jobs"][method]
        assert whole["jobs"] == 1 and whole["success_rate"] == float(job_result["success"])
        if job_result["state"] == "DONE":  # the whole job's time is that of its stages to PLAN
            stages = ("AWAIT_DEMO", "CLASSIFY", "DETECT", "PROMPT", "PLAN")
            total = sum(job_result["stage_s"].get(s, 0.0) for s in stages)
            assert whole["before_execution_ms"] == pytest.approx(1000.0 * total, abs=0.1)
    assert data["meta"]["machine"]["cores"] >= 1
    # what the hypervisor took while each method ran (None off Linux), beside its times
    stolen = data["meta"]["cpu_steal"]
    assert set(stolen) == {"vima", "mlm_n"}
    assert all(v is None or 0.0 <= v <= 1.0 for v in stolen.values())
    # and how fast the machine ran, before and after each method
    speed = data["meta"]["python_speed_before_after"]
    assert set(speed) == {"vima", "mlm_n"} and all(len(v) == 2 and min(v) > 0 for v in speed.values())
    text = (out / "bench_tasks.md").read_text()
    assert "| CPU stolen by the hypervisor | machine speed before / after (k loops/s) |" in text
    first = speed["mlm_n"]
    assert f"| {first[0]:.1f} / {first[1]:.1f} |" in text
    assert "## The classifier's own label of the demo's video type" in text
    assert "| 1 simple manipulation |" in text and "(68%)" in text and "(96%)" in text
    assert "## Every job of a method" in text
    assert "## Held for the operator" in text
    assert (out / "bench_tasks.png").stat().st_size > 1000


def test_paired_settings_apply_to_a_copy_of_the_cell() -> None:
    data = {"jobs": {"min_task_confidence": 0.6}, "stages": {"classifier": {"use": "vcm"}}}
    twin = bench.with_settings(
        data, ["jobs.detect_beside_classify=false", "stages.classifier.settings.threads=2", "name= x"]
    )
    assert twin["jobs"] == {"min_task_confidence": 0.6, "detect_beside_classify": False}
    assert twin["stages"]["classifier"] == {"use": "vcm", "settings": {"threads": 2}}
    assert twin["name"] == "x"
    assert data == {"jobs": {"min_task_confidence": 0.6}, "stages": {"classifier": {"use": "vcm"}}}
    with pytest.raises(ValueError, match="expected KEY=VALUE"):
        bench.with_settings(data, ["jobs.detect_beside_classify"])
    with pytest.raises(ValueError, match=r"jobs\.min_task_confidence is 0\.6, not a mapping"):
        bench.with_settings(data, ["jobs.min_task_confidence.x=1"])


def test_paired_runs_every_job_twice_and_reports_the_difference(
    job: Path, tmp_path: Path, capsys: pytest.CaptureFixture
) -> None:
    out = tmp_path / "out"
    shutil.copytree(job, out / "jobs" / "bright" / "task1" / "seed0000")
    parser = argparse.ArgumentParser()
    bench.setup(parser)
    common = ["--jobs", "1", "--tasks", "1", "--lighting", "bright", "--methods", "mlm_n", "--out", str(out),
              "--quiet"]  # fmt: skip
    args = parser.parse_args(
        [
            *common,
            "--json",
            str(out / "r.json"),
            "--keep-jobs",
            "--paired",
            "jobs.detect_beside_classify=false",
        ]
    )
    assert bench.run(args) == 0
    # the same scene and key frames whether DETECT's work ran beside CLASSIFY or after it
    from mlmd.jobfiles import JobStore

    (run,) = (out / "runs").iterdir()
    stored = [
        JobStore(run / name / "jobs").load_stage(f"{name}-bright-t1-s0000", stage)
        for name in ("mlm_n", "mlm_n-paired")
        for stage in ("DETECT", "OBSERVED")
    ]
    beside_scene, beside_observed, after_scene, after_observed = stored
    assert [(o.class_name, o.position) for o in beside_scene.objects] == [
        (o.class_name, o.position) for o in after_scene.objects
    ]
    assert [(f.index, f.kind, len(f.objects)) for f in beside_observed.key_frames] == [
        (f.index, f.kind, len(f.objects)) for f in after_observed.key_frames
    ]
    data = json.loads((out / "r.json").read_text())
    pairs = data["paired"]["mlm_n"]
    assert pairs["settings"] == ["jobs.detect_beside_classify=false"]
    (mine,), (theirs,) = data["jobs"]["mlm_n"], pairs["jobs"]
    assert (mine["task"], mine["seed"]) == (theirs["task"], theirs["seed"])
    assert pairs["overall"]["jobs"] == 1 and pairs["by_cell"]["bright"]["1"]["jobs"] == 1
    assert mine["state"] == theirs["state"] == "DONE"  # this job goes through either way
    stages = ("AWAIT_DEMO", "CLASSIFY", "DETECT", "PROMPT", "PLAN")
    a, b = (sum(j["stage_s"].get(s, 0.0) for s in stages) for j in (mine, theirs))
    assert pairs["overall"]["pairs"] == 1
    assert pairs["overall"]["median_difference_ms"] == pytest.approx(1000.0 * (b - a), abs=0.2)
    assert "--paired jobs.detect_beside_classify=false" in data["meta"]["command"]
    assert (
        "## Paired: every job also run with `jobs.detect_beside_classify=false`"
        in (out / "bench_tasks.md").read_text()
    )
    # a setting the cell does not have is refused before any job runs, by its key
    bad = parser.parse_args([*common, "--paired", "jobs.detect_besides=false"])
    assert bench.run(bad) == 2
    assert "detect_besides" in capsys.readouterr().err


def test_against_runs_every_job_also_with_another_checkouts_code(job: Path, tmp_path: Path) -> None:
    from mlmd_plugins.predictors.against import OtherCheckout

    root = Path(__file__).resolve().parent.parent
    other = tmp_path / "other"
    for part in ("mlmd", "plugins", "cell_configs"):
        shutil.copytree(root / part, other / part, ignore=shutil.ignore_patterns("__pycache__"))
    out = tmp_path / "out"
    shutil.copytree(job, out / "jobs" / "bright" / "task1" / "seed0000")
    parser = argparse.ArgumentParser()
    bench.setup(parser)
    common = ["--jobs", "1", "--tasks", "1", "--lighting", "bright", "--methods", "mlm_n", "--out", str(out)]
    args = parser.parse_args([*common, "--quiet", "--json", str(out / "r.json"), "--against", str(other)])
    assert bench.run(args) == 0
    data = json.loads((out / "r.json").read_text())
    pairs = data["paired"]["mlm_n"]
    assert pairs["settings"] == [f"the code of {other} (unknown)"]  # not a git checkout: no commit
    (mine,), (theirs,) = data["jobs"]["mlm_n"], pairs["jobs"]
    assert (mine["task"], mine["seed"]) == (theirs["task"], theirs["seed"])
    assert mine["state"] == theirs["state"] == "DONE" and pairs["overall"]["pairs"] == 1
    assert f"--against {other}" in data["meta"]["command"]
    # the other side's mlmd was imported from the other checkout, not from this one
    worker = OtherCheckout(other, "mlm_n", args, tmp_path / "again", tmp_path / "runs")
    try:
        assert worker.code == other / "mlmd"
    finally:
        worker.close()
    # a folder that holds no checkout is refused before any job runs
    assert bench.run(parser.parse_args([*common, "--against", str(tmp_path)])) == 2


def test_prepare_renders_only_the_missing_job_folders(job: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    cached = out / "jobs" / "bright" / "task1" / "seed0000"
    shutil.copytree(job, cached)
    stamp = (cached / "ground_truth.json").stat().st_mtime_ns
    parser = argparse.ArgumentParser()
    bench.setup(parser)
    args = parser.parse_args(
        ["--jobs", "1", "--tasks", "1", "--lighting", "bright", "--out", str(out), "--prepare", "--quiet"]
    )
    assert bench.run(args) == 0
    assert (cached / "ground_truth.json").stat().st_mtime_ns == stamp  # reused, not rendered again
    assert not (out / "runs").exists() and not (out / "bench_tasks.md").exists()  # nothing was run


def test_prepare_with_workers_renders_the_missing_folders_whole(job: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    shutil.copytree(job, out / "jobs" / "bright" / "task1" / "seed0000")
    parser = argparse.ArgumentParser()
    bench.setup(parser)
    flags = ["--jobs", "2", "--tasks", "1", "--lighting", "bright", "--prepare", "--quiet", "--workers", "2"]
    args = parser.parse_args([*flags, "--out", str(out)])
    assert bench.run(args) == 0
    task1 = out / "jobs" / "bright" / "task1"
    assert sorted(p.name for p in task1.iterdir()) == ["seed0000", "seed0001"]  # no half-written temporaries
    truth = json.loads((task1 / "seed0001" / "ground_truth.json").read_text())
    assert truth["task"] == 1 and truth["seed"] == 1 and (task1 / "seed0001" / "demo.mp4").stat().st_size > 0


def test_detector_weights_select_the_learned_detector(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser()
    bench.setup(parser)
    args = parser.parse_args(["--detector-weights-normal", "n20.pt", "--weights-small", "s.pt"])
    cell_n, data_n = bench.method_cell(CELL.source, "mlm_n", args, tmp_path)
    assert data_n["stages"]["detector"] == {"use": "learned", "settings": {"weights": "n20.pt"}}
    assert cell_n.stages.detector.use == "learned"
    _, data_s = bench.method_cell(CELL.source, "mlm_s", args, tmp_path)
    assert data_s["stages"]["detector"]["use"] == "opencv"  # no MLM(S) detector weights given
    assert data_s["stages"]["classifier"]["settings"]["weights"] == "s.pt"


def test_a_template_that_needs_the_operator_still_reads_the_demo() -> None:
    from mlmd.components import NeedsOperator, StageError
    from mlmd.machine import State
    from mlmd.runner import OBSERVED

    observed = ObservedDemo(demo=None, key_frames=(), unread=())  # type: ignore[arg-type]
    records = {OBSERVED: observed, State.DETECT: argparse.Namespace(capture=None)}

    class Store:
        def load_stage(self, job_id, key):
            return records[key]

    def template(error):
        def fill(observed, scene, job):
            if error is not None:
                raise error("x")

        return argparse.Namespace(fill=fill)

    templates = {1: template(None), 2: template(StageError), 6: template(NeedsOperator)}
    plugins = argparse.Namespace(task_templates=lambda: templates)
    assert bench.template_readings(plugins, Store(), "j", None, None) == {1: True, 2: False, 6: True}
