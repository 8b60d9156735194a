"""`mlmd bench prompt`: the paper's prompt-generation check (section 4.4) over synthetic jobs.

Each job runs through the cell's own stages (the same runner as the daemon) up to and
including PROMPT: the demo is classified, the scene and the demo's key frames detected,
the task's template filled. A prompt *passes the check* when its text equals the template
and each image placeholder holds an image of the kind it asks for (the paper's measure);
it is also *correct* when its object images show the classes the ground truth says
(``ground_truth.json``, written by the synthetic cell beside the demo).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import yaml

from mlmd.config import load_cell_config, shipped_config
from mlmd.jobfiles import JOB_YAML, JobStore
from mlmd.journal import Journal
from mlmd.machine import State
from mlmd.plugins import Plugins
from mlmd.prompting import check_prompt
from mlmd.runner import JobRunner, build_components

TASK_NUMBERS = (1, 2, 3, 4, 5, 6)
NOUNS = ("dax", "blicket")


def setup(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, help="cell config (default: the embedded simulated cell)")
    parser.add_argument("--jobs", type=int, default=5, help="jobs per task and lighting (default 5)")
    parser.add_argument("--seed", type=int, default=1000, help="first job seed (test seeds: keep >= 1000)")
    parser.add_argument("--tasks", default="1,2,3,4,5,6", help="comma-separated task numbers")
    parser.add_argument("--cache", type=Path, help="keep rendered job folders here and reuse them")
    parser.add_argument("--json", type=Path, help="write the results as JSON")
    parser.add_argument(
        "--given-task",
        action="store_true",
        help="give each job its task instead of classifying its demo (no classifier needed)",
    )


def expected_classes(truth: dict[str, Any]) -> list[str] | None:
    """The classes the prompt's object images must show, in order, from the ground truth."""
    names = {o["id"]: o["class_name"] for o in truth["current_scene"]["objects"]}
    picks, task = truth["picks"], truth["task"]
    if task in (1, 3):
        return [names[picks[0]["object_id"]], names[picks[0]["container_id"]]]
    if task == 4:
        return [names[picks[0]["object_id"]]]
    if task == 5:
        return [names[picks[0]["container_id"]]]
    if task == 6:
        order = truth["container_order"]
        return [names[picks[0]["object_id"]], names[order[0]], names[order[1]]]
    return None  # task 2 shows a scene image only


def run(args: argparse.Namespace) -> int:
    cell = load_cell_config(args.config or shipped_config())
    plugins = Plugins.for_cell(cell)
    state = Path(tempfile.mkdtemp(prefix="mlmd-bench-prompt-"))
    skip = ("classifier",) if args.given_task else ()
    components = build_components(cell, plugins, state / "data", skip=skip)
    runner = JobRunner(cell, plugins, Journal(state / "journal.db"), JobStore(state / "jobs"), components)
    tasks = [int(t) for t in args.tasks.split(",")]
    rows = []
    for lighting in ("bright", "dim"):
        for task in tasks:
            for seed in range(args.seed, args.seed + args.jobs):
                rows.append(_one_job(runner, task, seed, lighting, args.cache, args.given_task))
                print(f"\r{len(rows)}/{2 * len(tasks) * args.jobs} jobs", end="", file=sys.stderr)
    print(file=sys.stderr)
    report = _summarise(rows, cell, args)
    _print(report)
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    return 0


def _one_job(
    runner: JobRunner, task: int, seed: int, lighting: str, cache: Path | None, given: bool
) -> dict[str, Any]:
    """Run one synthetic job up to its prompt and judge the prompt."""

    job_id = f"t{task}-{lighting}-{seed}"
    folder = runner.store.input_folder(job_id)
    request: dict[str, Any] = {"options": {"task": task, "seed": seed, "lighting": lighting}}
    if task == 3:
        request["nouns"] = list(NOUNS)
    cached = cache / job_id if cache else None
    if cached and cached.exists():
        shutil.copytree(cached, folder)
    else:
        folder.mkdir(parents=True)
        (folder / JOB_YAML).write_text(yaml.safe_dump(request))
    runner.journal.create_job(job_id, "bench", {**request, "task": task} if given else request)
    started = time.perf_counter()
    runner.run_through(job_id, State.PROMPT)
    elapsed = time.perf_counter() - started
    if cached and not cached.exists():
        shutil.copytree(folder, cached)
    record = runner.journal.get(job_id)
    row: dict[str, Any] = {"task": task, "lighting": lighting, "seed": seed, "s_to_prompt": round(elapsed, 3)}
    try:
        prompt = runner.store.load_stage(job_id, State.PROMPT)
    except KeyError:
        last = runner.journal.transitions(job_id)[-1]
        return {
            **row,
            "check": False,
            "correct": False,
            "failed_in": str(last.from_state),
            "reason": record.reason,
        }
    row["check"] = not check_prompt(prompt)
    label = runner.store.load_stage(job_id, State.CLASSIFY)
    row["classified_task"] = label.task
    truth_path = folder / "ground_truth.json"
    if truth_path.exists():
        expected = expected_classes(json.loads(truth_path.read_text()))
        shown = [s.object.class_name for s in prompt.segments if s.object is not None]
        row["correct"] = row["check"] and label.task == task and (expected is None or shown == expected)
    return row


def _rate(rows: list[dict[str, Any]], key: str) -> float | None:
    return round(sum(bool(r.get(key)) for r in rows) / len(rows), 4) if rows else None


def _summarise(rows: list[dict[str, Any]], cell: Any, args: argparse.Namespace) -> dict[str, Any]:
    by: dict[str, Any] = {}
    for lighting in ("bright", "dim"):
        for task in sorted({r["task"] for r in rows}):
            sel = [r for r in rows if r["task"] == task and r["lighting"] == lighting]
            by[f"task{task}_{lighting}"] = {
                "jobs": len(sel),
                "check": _rate(sel, "check"),
                "correct": _rate(sel, "correct"),
            }
    failures: dict[str, int] = {}
    for r in rows:
        if "reason" in r:
            failures[r["reason"][:120]] = failures.get(r["reason"][:120], 0) + 1
    return {
        "benchmark": "prompt",
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
        },
        "settings": {
            "config": str(cell.source),
            "jobs_per_task_and_lighting": args.jobs,
            "first_seed": args.seed,
            "stages": {k: getattr(cell.stages, k).use for k in ("classifier", "detector")},
        },
        "check_rate": _rate(rows, "check"),
        "correct_rate": _rate(rows, "correct"),
        "by_task": by,
        "median_s_to_prompt": statistics.median(r["s_to_prompt"] for r in rows) if rows else None,
        "failures": dict(sorted(failures.items(), key=lambda kv: -kv[1])),
        "jobs": rows,
    }


def _print(report: dict[str, Any]) -> None:
    print(f"prompt generation ({report['settings']['stages']}), {report['machine']['cpus']} CPUs")
    print(f"{'task':8} {'bright check':>13} {'correct':>8} {'dim check':>10} {'correct':>8}")
    for task in TASK_NUMBERS:
        b, d = report["by_task"].get(f"task{task}_bright"), report["by_task"].get(f"task{task}_dim")
        if b is None:
            continue
        print(f"{task:<8} {b['check']:>13.0%} {b['correct']:>8.0%} {d['check']:>10.0%} {d['correct']:>8.0%}")
    print(
        f"overall: check {report['check_rate']:.1%}, correct {report['correct_rate']:.1%}; "
        f"median {report['median_s_to_prompt']:.2f} s per job up to the prompt (rendering included)"
    )
    for reason, n in list(report["failures"].items())[:8]:
        print(f"  {n:3} x {reason}")
