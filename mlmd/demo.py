"""``mlmd demo``: one full job on a cell, stage by stage, printing what each stage did.

The job is the same a daemon would run (same runner, same journal, same record layout)
but in this process, in a fresh state directory. The job folder holds only a job.yaml
whose options ask the cell's sources for a demo of ``task``; the embedded simulated
cell's synthetic camera renders it. A stage with no installed component is reported
plainly and the job stops there: nothing pretends to be a stage it is not.
"""

from __future__ import annotations

import time
from pathlib import Path

import yaml

from mlmd.config import CellConfig
from mlmd.jobfiles import JOB_YAML, JobStore, new_job_id
from mlmd.journal import Journal
from mlmd.machine import HOLDING, TERMINAL, WORKING, State
from mlmd.plugins import Plugins
from mlmd.runner import STAGE_KINDS, JobRunner


def _build(cell: CellConfig, plugins: Plugins, data_dir: Path) -> tuple[dict, dict[str, str]]:
    """Every component the cell selects that can be built, and why each other one cannot."""
    from mlmd.config import ConfigError
    from mlmd.plugins import PluginError

    built, unavailable = {}, {}
    for kind in (k for kinds in STAGE_KINDS.values() for k in kinds):
        name = getattr(cell.stages, kind).use
        if name not in plugins.components(kind):
            unavailable[kind] = f"no {kind} named {name!r} is installed"
            continue
        try:
            built[kind] = plugins.build(cell, kind, data_dir)
        except (ConfigError, PluginError) as exc:
            unavailable[kind] = f"the {kind} {name!r} cannot start: {exc}"
    return built, unavailable


def _missing(state: State, unavailable: dict[str, str], plugins: Plugins) -> list[str]:
    missing = [unavailable[kind] for kind in STAGE_KINDS[state] if kind in unavailable]
    if state == State.PROMPT and not plugins.task_templates():
        missing.append("no task templates are installed")
    return missing


def run_demo(
    cell: CellConfig,
    state_dir: Path,
    task: int = 1,
    seed: int = 7,
    lighting: str = "bright",
    play_operator: bool = True,
) -> int:
    """Run one job end to end; return 0 when it reached DONE, 1 otherwise.

    There is no operator at a demo, so by default the demo answers the holds as one
    would, knowing which task it demonstrated: at CONFIRM_TASK it confirms or overrides to
    that task, at CONFIRM_PLAN it confirms; each answer is printed and journaled as the
    operator's. With ``play_operator=False`` it stops at the first hold.
    """
    plugins = Plugins.for_cell(cell)
    print(f"mlmd demo: cell {cell.name!r} ({cell.source}), task {task}, seed {seed}, {lighting}")
    print(f"record: {state_dir}")
    components, unavailable = _build(cell, plugins, state_dir / "data")
    for component in components.values():
        getattr(component, "activate", lambda: None)()
    journal = Journal(state_dir / "journal.db")
    store = JobStore(state_dir / "jobs")
    job_id = new_job_id()
    folder = store.input_folder(job_id)
    folder.mkdir(parents=True)
    request: dict = {"options": {"task": task, "seed": seed, "lighting": lighting}}
    if task == 3:
        request["nouns"] = ["dax", "blicket"]  # task 3's novel nouns come with the job
    (folder / JOB_YAML).write_text(yaml.safe_dump(request))
    journal.create_job(job_id, "demo", {**request, "name": "demo"})
    runner = JobRunner(cell, plugins, journal, store, components)
    try:
        return _run(runner, job_id, unavailable, plugins, task if play_operator else None)
    finally:
        for component in components.values():
            getattr(component, "deactivate", lambda: None)()
        journal.close()


def _run(
    runner: JobRunner, job_id: str, unavailable: dict[str, str], plugins: Plugins, operator: int | None
) -> int:
    state = runner.journal.get(job_id).state
    while state not in TERMINAL:
        if state in HOLDING:
            why = runner.journal.transitions(job_id)[-1].detail
            if operator is None or state == State.INTERRUPTED:
                print(f"result: {state}, held for the operator: {why}")
                return 1
            state = _answer(runner, job_id, state, operator)
            continue
        missing = _missing(state, unavailable, plugins)
        if missing:
            print(f"{state:11} NOT AVAILABLE in this installation: {'; '.join(missing)}")
            rest = WORKING[WORKING.index(state) + 1 :]
            if rest:
                print(f"{'':11} not reached: {', '.join(rest)}")
            print(f"result: the job stopped at {state}; that stage is not available in this installation")
            return 1
        started = time.perf_counter()
        state_before, state = state, runner.step(job_id)
        last = runner.journal.transitions(job_id)[-1]
        took = (time.perf_counter() - started) * 1000
        print(f"{state_before:11} {last.outcome:8} {took:8.1f} ms  {last.detail}")
    record = runner.journal.get(job_id)
    print(f"result: {state}" + (f" ({record.reason})" if record.reason else ""))
    return 0 if state == State.DONE else 1


def _answer(runner: JobRunner, job_id: str, state: State, task: int) -> State:
    """Play the operator at a hold, as a person at the cell would, and say so."""
    if state == State.CONFIRM_TASK:
        label = runner.store.load_stage(job_id, State.CLASSIFY)
        action = "confirm" if label.task == task else "override"
        new = runner.operator(
            job_id, action, task=task, reason=f"operator (played by mlmd demo): {action} task {task}"
        )
    else:
        action = "confirm"
        new = runner.operator(job_id, action, reason="operator (played by mlmd demo): confirm the plan")
    print(f"{state:11} {action:8} {'':11}  operator (played by mlmd demo, the demo is of task {task})")
    return new
