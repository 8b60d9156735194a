"""The job runner in-process, with the test cell's components: every path a job can take."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from mlmd.config import load_cell_config
from mlmd.jobfiles import JobStore
from mlmd.journal import Journal
from mlmd.machine import Outcome, State, TransitionError
from mlmd.plugins import Plugins
from mlmd.runner import JobRunner, build_components
from tests.support import write_job, write_test_config


def make_runner(tmp_path: Path, **jobs: object) -> JobRunner:
    cell = load_cell_config(write_test_config(tmp_path / "cell.yaml", **jobs))
    plugins = Plugins.for_cell(cell)
    components = build_components(cell, plugins, tmp_path / "data")
    return JobRunner(cell, plugins, Journal(tmp_path / "journal.db"), JobStore(tmp_path / "jobs"), components)


def new_job(runner: JobRunner, job_id: str = "j1", task: int = 2, request: dict | None = None) -> str:
    write_job(runner.store.input_folder(job_id), task=task)
    runner.journal.create_job(job_id, "test", request or {})
    return job_id


def path_of(runner: JobRunner, job_id: str) -> list[tuple[str, str]]:
    return [(str(t.from_state), t.outcome) for t in runner.journal.transitions(job_id)[1:]]


def test_a_job_runs_every_stage_to_done(with_testcell: None, tmp_path: Path) -> None:
    runner = make_runner(tmp_path)
    job = new_job(runner, task=2)
    assert runner.run_to_rest(job) == State.DONE
    assert path_of(runner, job) == [
        (s, "ok") for s in ("AWAIT_DEMO", "CLASSIFY", "DETECT", "PROMPT", "PLAN", "EXECUTE")
    ]
    last = runner.journal.transitions(job)[-1]
    assert last.data["goal_reached"] is True
    assert runner.store.load_stage(job, State.CLASSIFY).task == 2
    assert runner.store.load_stage(job, State.EXECUTE).completed


def test_observer_hooks_see_every_state(with_testcell: None, tmp_path: Path) -> None:
    from mlmd import hookimpl

    seen = []

    class Observer:
        @hookimpl
        def before_state(self, job, state):
            seen.append(("before", str(state)))

        @hookimpl
        def after_state(self, job, state, outcome, detail):
            seen.append(("after", str(state)))
            raise RuntimeError("observers must not break jobs")

    runner = make_runner(tmp_path)
    runner.plugins.manager.register(Observer())
    job = new_job(runner)
    assert runner.run_to_rest(job) == State.DONE
    assert seen[:2] == [("before", "AWAIT_DEMO"), ("after", "AWAIT_DEMO")]
    assert len(seen) == 12


def test_an_unsure_label_waits_for_the_operator(
    with_testcell: None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # 40 %, and the template reads the demo: 97 % together, short of the cell's 99 %
    monkeypatch.setenv("MLMD_TEST_CONFIDENCE", "0.4")
    runner = make_runner(tmp_path, min_task_confidence=0.99)
    job = new_job(runner, task=4)
    assert runner.run_to_rest(job) == State.CONFIRM_TASK
    detail = runner.journal.transitions(job)[-1].detail
    assert "40.0%" in detail and "97%" in detail and "99%" in detail
    with pytest.raises(TransitionError):
        runner.operator(job, "override", task=99)
    assert runner.operator(job, "override", task=5) == State.DETECT
    assert runner.store.load_stage(job, State.CLASSIFY).task == 5
    assert runner.store.load_stage(job, State.CLASSIFY).decided_by == "operator"
    assert runner.run_to_rest(job) == State.DONE


def test_confirm_keeps_the_label_and_reject_aborts(
    with_testcell: None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MLMD_TEST_CONFIDENCE", "0.4")
    runner = make_runner(tmp_path, min_task_confidence=0.99)
    a, b = new_job(runner, "a", task=4), new_job(runner, "b", task=4)
    runner.run_to_rest(a), runner.run_to_rest(b)
    assert runner.operator(a, "confirm") == State.DETECT
    assert runner.store.load_stage(a, State.CLASSIFY).task == 4
    assert runner.operator(b, "reject") == State.ABORTED


def test_cell_can_hold_every_plan_for_confirmation(
    with_testcell: None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    log = tmp_path / "executions.log"
    monkeypatch.setenv("MLMD_TEST_LOG", str(log))
    runner = make_runner(tmp_path, confirm_before_execute=True)
    job = new_job(runner)
    assert runner.run_to_rest(job) == State.CONFIRM_PLAN
    assert not log.exists()  # nothing reached the robot before the confirmation
    assert runner.operator(job, "confirm") == State.EXECUTE
    assert runner.run_to_rest(job) == State.DONE
    assert log.read_text().count("execute") == 1


def test_task_override_skips_the_classifier(
    with_testcell: None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MLMD_TEST_FAIL", "CLASSIFY")
    runner = make_runner(tmp_path)
    job = new_job(runner, request={"task": 6})
    assert runner.run_to_rest(job) == State.DONE
    label = runner.store.load_stage(job, State.CLASSIFY)
    assert (label.task, label.decided_by) == (6, "job")


def test_an_override_to_an_unregistered_task_fails_with_the_registered_ones(
    with_testcell: None, tmp_path: Path
) -> None:
    runner = make_runner(tmp_path)
    job = new_job(runner, request={"task": 9})
    assert runner.run_to_rest(job) == State.FAILED
    assert "task: 9 has no task template; registered: [1, 2, 3, 4, 5, 6]" in runner.journal.get(job).reason


@pytest.mark.parametrize("stage", ["AWAIT_DEMO", "CLASSIFY", "DETECT", "PROMPT", "PLAN"])
def test_a_failing_stage_fails_the_job_with_its_reason(
    with_testcell: None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, stage: str
) -> None:
    monkeypatch.setenv("MLMD_TEST_FAIL", stage)
    runner = make_runner(tmp_path)
    job = new_job(runner)
    assert runner.run_to_rest(job) == State.FAILED
    record = runner.journal.get(job)
    assert record.reason == f"test cell: {stage} told to fail"
    assert runner.journal.transitions(job)[-1].from_state == State(stage)


def test_a_crashing_plugin_fails_the_job_not_the_runner(with_testcell: None, tmp_path: Path) -> None:
    runner = make_runner(tmp_path)

    def explode(*args, **kwargs):
        raise ZeroDivisionError("plugin bug")

    runner.components["detector"].detect = explode
    job = new_job(runner)
    assert runner.run_to_rest(job) == State.FAILED
    assert "DETECT crashed: ZeroDivisionError: plugin bug" in runner.journal.get(job).reason
    other = new_job(runner, "j2")
    del runner.components["detector"].detect  # the class's own method again
    assert runner.run_to_rest(other) == State.DONE


def test_an_unsafe_plan_never_reaches_the_backend(
    with_testcell: None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import dataclasses

    log = tmp_path / "executions.log"
    monkeypatch.setenv("MLMD_TEST_LOG", str(log))
    runner = make_runner(tmp_path)
    planner = runner.components["planner"]
    honest = planner.plan

    def unchecked(actions, scene):
        return dataclasses.replace(honest(actions, scene), checks={})

    planner.plan = unchecked
    job = new_job(runner)
    assert runner.run_to_rest(job) == State.FAILED
    assert "collision" in runner.journal.get(job).reason
    assert not log.exists()


def test_cancel_between_stages_and_while_held(with_testcell: None, tmp_path: Path) -> None:
    runner = make_runner(tmp_path, confirm_before_execute=True)
    a, b = new_job(runner, "a"), new_job(runner, "b")
    runner.step(a)
    assert runner.operator(a, "cancel") == State.CLASSIFY  # takes effect at the next boundary
    assert runner.step(a) == State.ABORTED
    assert runner.journal.transitions(a)[-1].outcome == Outcome.CANCEL
    assert runner.run_to_rest(b) == State.CONFIRM_PLAN
    assert runner.operator(b, "cancel") == State.ABORTED
    with pytest.raises(TransitionError, match="already ABORTED"):
        runner.operator(b, "confirm")


def test_recover_marks_executing_jobs_interrupted(with_testcell: None, tmp_path: Path) -> None:
    runner = make_runner(tmp_path)
    job = new_job(runner)
    for _ in range(5):
        runner.step(job)
    assert runner.journal.get(job).state == State.EXECUTE
    assert runner.recover() == [job]
    assert runner.journal.get(job).state == State.INTERRUPTED
    assert runner.step(job) == State.INTERRUPTED  # held: nothing runs without the operator
    assert runner.operator(job, "confirm") == State.DETECT
    assert runner.run_to_rest(job) == State.DONE


def test_a_task_whose_template_cannot_read_the_demo_gives_way_to_the_next(
    with_testcell: None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # the classifier: task 4 at 55%, task 5 at 45%; task 4's template refuses the demo
    monkeypatch.setenv("MLMD_TEST_CONFIDENCE", "0.55")
    monkeypatch.setenv("MLMD_TEST_RUNNER_UP", "5")
    monkeypatch.setenv("MLMD_TEST_REFUSE", "4")
    runner = make_runner(tmp_path, min_task_confidence=0.6)
    job = new_job(runner, task=4)
    assert runner.run_to_rest(job) == State.DONE  # 5 reads and 4 refused: over 99%
    label = runner.store.load_stage(job, State.CLASSIFY)
    assert (label.task, label.decided_by) == (5, "demo")
    assert runner.store.load_stage(job, State.PROMPT).task == 5
    # refused as well, nothing reads the demo: the most probable task's reason fails the job
    monkeypatch.setenv("MLMD_TEST_REFUSE", "4,5")
    other = new_job(runner, "other", task=4)
    assert runner.run_to_rest(other) == State.FAILED
    assert "task 4's template told to refuse" in runner.journal.get(other).reason


def test_a_reading_the_classifier_all_but_ruled_out_waits_for_the_operator(
    with_testcell: None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MLMD_TEST_CONFIDENCE", "0.999")  # task 4; task 5 gets the other 0.1%
    monkeypatch.setenv("MLMD_TEST_RUNNER_UP", "5")
    monkeypatch.setenv("MLMD_TEST_REFUSE", "4")
    runner = make_runner(tmp_path, min_task_confidence=0.6)
    job = new_job(runner, task=4)
    assert runner.run_to_rest(job) == State.CONFIRM_TASK
    detail = runner.journal.transitions(job)[-1].detail
    assert "task 5" in detail and "classifier's 0.1% that is 31%" in detail
    assert "task 4 does not read it" in detail
    assert runner.store.load_stage(job, State.CLASSIFY).task == 5  # what a confirm confirms
    assert runner.operator(job, "confirm") == State.DETECT
    assert runner.run_to_rest(job) == State.DONE


def _stage_s(runner: JobRunner, job_id: str) -> dict[str, float]:
    return {str(t.from_state): t.data["elapsed_s"] for t in runner.journal.transitions(job_id)[1:]}


@pytest.mark.parametrize("beside", [True, False])
def test_detect_work_runs_beside_the_classifier_when_the_cell_allows(
    with_testcell: None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, beside: bool
) -> None:
    # the scene and the demo's START and END: three detections of 0.2 s, one at a time
    # (the test detector is not thread-safe), all within the classifier's 1 s
    monkeypatch.setenv("MLMD_TEST_SLEEP", "CLASSIFY=1.0,DETECT=0.2")
    runner = make_runner(tmp_path, detect_beside_classify=beside)
    job = new_job(runner, task=2)
    assert runner.run_to_rest(job) == State.DONE
    stage_s = _stage_s(runner, job)
    detect = next(t for t in runner.journal.transitions(job) if t.from_state == State.DETECT)
    assert detect.data["beside_classify"] is beside
    assert detect.data["key_frames"] == len(runner.store.load_stage(job, "OBSERVED").key_frames) >= 2
    if beside:
        assert stage_s["DETECT"] < 0.3 and stage_s["CLASSIFY"] >= 1.0
    else:
        assert stage_s["DETECT"] >= 0.6


def test_detect_work_begun_beside_classify_is_saved_there(with_testcell: None, tmp_path: Path) -> None:
    runner = make_runner(tmp_path)
    job = new_job(runner, task=2)
    assert runner.run_through(job, State.CLASSIFY) == State.DETECT
    scene, observed = runner._early[job].result()
    # in the record before DETECT runs: DETECT only collects them
    fresh = JobStore(tmp_path / "jobs")  # no values kept in memory: what is on disk
    assert len(fresh.load_stage(job, State.DETECT).objects) == len(scene.objects)
    assert len(fresh.load_stage(job, "OBSERVED").key_frames) == len(observed.key_frames)
    assert runner.run_to_rest(job) == State.DONE


def test_detect_work_started_for_a_job_that_fails_classification_is_dropped(
    with_testcell: None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MLMD_TEST_FAIL", "CLASSIFY")
    runner = make_runner(tmp_path)
    job = new_job(runner)
    assert runner.run_to_rest(job) == State.FAILED
    assert runner._early == {}  # nothing held for a DETECT that will not come
    monkeypatch.delenv("MLMD_TEST_FAIL")
    assert runner.run_to_rest(new_job(runner, "j2")) == State.DONE


def test_the_prompt_record_is_written_beside_execute_and_again_after_a_restart(
    with_testcell: None, tmp_path: Path
) -> None:
    runner = make_runner(tmp_path)
    job = new_job(runner)
    assert runner.run_through(job, State.PLAN) == State.EXECUTE
    assert job in runner._records  # begun as PLAN ended, for EXECUTE to collect
    assert runner.run_to_rest(job) == State.DONE
    record = runner.store.folder(job) / "prompt"
    assert (record / "prompt.json").is_file() and (record / "prompt.png").is_file()
    assert runner._records == {}
    # a restart between PLAN and EXECUTE (the record's writing cut short): EXECUTE writes it
    second = new_job(runner, "j2")
    assert runner.run_through(second, State.PLAN) == State.EXECUTE
    runner._records[second].result()
    shutil.rmtree(runner.store.folder(second) / "prompt")
    restarted = JobRunner(
        runner.cell, runner.plugins, runner.journal, JobStore(tmp_path / "jobs"), runner.components
    )
    assert restarted.run_to_rest(second) == State.DONE
    assert (restarted.store.folder(second) / "prompt" / "prompt.png").is_file()


def test_a_job_stopping_at_plan_leaves_it_with_its_prompt_record(
    with_testcell: None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "held").mkdir()
    (tmp_path / "failed").mkdir()
    held = make_runner(tmp_path / "held", confirm_before_execute=True)
    job = new_job(held)
    assert held.run_to_rest(job) == State.CONFIRM_PLAN
    assert (held.store.folder(job) / "prompt" / "prompt.png").is_file()  # the operator reads it
    assert held._records == {}
    monkeypatch.setenv("MLMD_TEST_FAIL", "PLAN")
    failed = make_runner(tmp_path / "failed")
    job = new_job(failed)
    assert failed.run_to_rest(job) == State.FAILED
    assert (failed.store.folder(job) / "prompt" / "prompt.png").is_file()


def test_a_prompt_record_that_cannot_be_written_is_said_when_the_job_has_executed(
    with_testcell: None, tmp_path: Path
) -> None:
    runner = make_runner(tmp_path)
    job = new_job(runner)
    runner.store.folder(job).mkdir(parents=True, exist_ok=True)
    (runner.store.folder(job) / "prompt").write_text("a file where the record's folder goes")
    assert runner.run_to_rest(job) == State.DONE  # the motion is done: the job is not failed for it
    executed = runner.journal.transitions(job)[-1]
    assert (
        executed.from_state == State.EXECUTE and "the prompt record could not be written" in executed.detail
    )


class ReadsObjects:
    """A classifier that reads the demo's objects: what ``observed`` gave it, then the test
    cell's label."""

    reads_demo_objects = True

    def __init__(self, inner) -> None:
        self.inner = inner
        self.seen: list[object] = []

    def classify(self, demo, job, observed=None):
        self.seen.append("not given" if observed is None else observed())
        return self.inner.classify(demo, job)


@pytest.mark.parametrize("beside", [True, False])
def test_a_classifier_reading_the_demos_objects_gets_start_and_end_as_detected(
    with_testcell: None, tmp_path: Path, beside: bool
) -> None:
    runner = make_runner(tmp_path, detect_beside_classify=beside)
    classifier = ReadsObjects(runner.components["classifier"])
    runner.components["classifier"] = classifier
    job = new_job(runner, task=2)
    assert runner.run_to_rest(job) == State.DONE
    (seen,) = classifier.seen
    classified = next(t for t in runner.journal.transitions(job) if t.from_state == State.CLASSIFY)
    if not beside:
        assert seen == "not given"  # nothing is detected beside it to wait for
        assert "demo_objects" not in classified.data
        return
    assert classified.data["demo_objects"] == "read"  # the journal says the label rests on them
    assert [str(f.kind) for f in seen.key_frames] == ["start", "end"]  # PAUSE frames unread
    # the test detector's cube and container in each
    assert all({o.class_name for o in f.objects} == {"square", "white_container"} for f in seen.key_frames)
    assert runner._early_seen == {}


def test_a_failing_early_detection_leaves_the_classifier_without_objects_and_fails_detect(
    with_testcell: None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MLMD_TEST_FAIL", "DETECT")
    runner = make_runner(tmp_path)
    classifier = ReadsObjects(runner.components["classifier"])
    runner.components["classifier"] = classifier
    job = new_job(runner)
    assert runner.run_to_rest(job) == State.FAILED
    assert classifier.seen == [None]  # classified without them: DETECT reports the failure
    classified = next(t for t in runner.journal.transitions(job) if t.from_state == State.CLASSIFY)
    assert classified.data["demo_objects"] == "not detected"
    failed = runner.journal.transitions(job)[-1]
    assert failed.from_state == State.DETECT and "DETECT told to fail" in failed.detail


def test_a_classifier_offered_the_objects_that_does_not_ask_is_journalled_so(
    with_testcell: None, tmp_path: Path
) -> None:
    runner = make_runner(tmp_path)
    inner = runner.components["classifier"]

    class Sure(ReadsObjects):
        def classify(self, demo, job, observed=None):
            return self.inner.classify(demo, job)  # sure without them: observed never called

    runner.components["classifier"] = Sure(inner)
    job = new_job(runner)
    assert runner.run_to_rest(job) == State.DONE
    classified = next(t for t in runner.journal.transitions(job) if t.from_state == State.CLASSIFY)
    assert classified.data["demo_objects"] == "not asked for"
