"""``mlmd bench tasks``: the paper's Table IV in the simulated cell.

Every job is a full pipeline through :class:`mlmd.runner.JobRunner`: a synthetic demo video
and RGB-D scene (job folders written by the synthetic cell, cached under ``--out`` and
reused by every method, since rendering one costs seconds), then classify, detect,
prompt, plan (predictor + Drake planner + safety gate) and simulated execution in
``drake_sim``. Success is judged by the synthetic ground truth (the paper's test: every
outline inside its target; task 6 also checks the visits in order), independently of the
task template's own ``goal_reached``, which is reported beside it.

Methods: ``vima`` (the baseline predictor ``vima_oneshot``), ``mlm_s`` and ``mlm_n`` (the
``grounded`` predictor with the classifier's and detector's weights of MLM(S)-sized and
MLM(N)-sized training, from ``--weights-small``/``--weights-normal`` and
``--detector-weights-small``/``--detector-weights-normal``). Where a stage's component
cannot be built as configured (no weights, a detector not installed) the bench says so and
runs with what is installed: the job's task given instead of the classifier, the
``opencv`` detector instead of a missing one.

``--paired KEY=VALUE`` runs every job a second time with a cell setting changed, the two
runs of a job back to back in alternating order, and reports the median of the paired
differences in time before execution: this machine's speed drifts by tens of percent
between whole runs, never between the two halves of a pair. ``--against CHECKOUT`` does
the same with another checkout's code for the second run (:mod:`.against`).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from mlmd.host import cpu_ticks, machine_facts, python_speed, steal_since
from mlmd.model import TASKS, video_type_of_task

LIGHTINGS = ("bright", "dim")
METHODS = {"vima": "VIMA one-shot", "mlm_s": "MLM(S)", "mlm_n": "MLM(N)"}
#: Table IV of the paper (VIMA-Bench), success in percent: VIMA one-shot, MLM(S), MLM(N)
PAPER = {1: (68, 88, 96), 2: (68, 80, 96), 3: (64, 68, 92), 4: (72, 72, 84), 5: (0, 68, 80), 6: (36, 64, 76)}
STAGES = ("AWAIT_DEMO", "CLASSIFY", "DETECT", "PROMPT", "PLAN", "EXECUTE")
#: a detection is the truth's object of its class nearest to it, within this distance (m)
MATCH_RADIUS_M = 0.03


def setup(parser: argparse.ArgumentParser) -> None:
    """Arguments of ``mlmd bench tasks``."""
    parser.add_argument(
        "--jobs", type=int, default=2, help="jobs per task and lighting (the paper's figure: 50)"
    )
    parser.add_argument(
        "--out", type=Path, default=Path("bench_tasks"), help="job cache, runs and the report"
    )
    parser.add_argument("--json", type=Path, default=None, help="also write the results as JSON here")
    parser.add_argument("--cell", type=Path, default=None, help="cell config (default: the simulated cell)")
    parser.add_argument("--tasks", default="1,2,3,4,5,6", help="comma-separated task numbers")
    parser.add_argument("--lighting", default="bright,dim", help="comma-separated: bright, dim")
    parser.add_argument(
        "--methods", default="vima,mlm_s,mlm_n", help=f"comma-separated: {', '.join(METHODS)}"
    )
    parser.add_argument("--seed", type=int, default=0, help="first job seed")
    for size in ("small", "normal"):
        parser.add_argument(
            f"--weights-{size}", type=Path, default=None, help=f"VCM weights, MLM({size[0].upper()})"
        )
        parser.add_argument(
            f"--detector-weights-{size}",
            type=Path,
            default=None,
            help=f"detector weights, MLM({size[0].upper()})",
        )
    parser.add_argument(
        "--backend-mode",
        choices=("dynamic", "kinematic"),
        default=None,
        help="drake_sim's mode for every job (default: the cell's; kinematic is ~100x faster)",
    )
    parser.add_argument(
        "--prepare",
        action="store_true",
        help="only render the job folders into --out's cache (rendering is most of a first run)",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=1,
        help="processes that render missing job folders (the jobs themselves run one at a time, "
        "so that their stage times are not shared)",
    )
    parser.add_argument(
        "--keep-jobs",
        action="store_true",
        help="keep every job's state under --out/runs (by default only the failed jobs' are kept)",
    )
    parser.add_argument(
        "--paired",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="run every job twice, also with this cell setting (a dotted key, a YAML value; "
        "repeatable), in alternating order, and report the median paired difference in time "
        "before execution: a change measured where the machine cannot drift between the two",
    )
    parser.add_argument(
        "--against",
        type=Path,
        metavar="CHECKOUT",
        help="run every job twice, also with the code of another checkout of mlmd (a git "
        "worktree, e.g. of the commit before a change), in alternating order, and report the "
        "median paired difference as --paired does",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress lines")


# --------------------------------------------------------------------------- job folders


def job_folder(out: Path, task: int, seed: int, lighting: str, cell) -> Path:
    """The cached job folder of (task, seed, lighting), written on first use."""
    folder = out / "jobs" / lighting / f"task{task}" / f"seed{seed:04d}"
    if (folder / "ground_truth.json").is_file():
        return folder
    from mlmd_plugins.synthetic.job import write_job_folder

    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".seed{seed:04d}-"))
    write_job_folder(tmp, task, seed, lighting, cell)
    if folder.exists():
        shutil.rmtree(folder)
    tmp.rename(folder)  # complete folders only: a crash leaves a temporary, never a half job
    return folder


def job_folders(
    out: Path, keys: Sequence[tuple[str, int, int]], cell, cell_path: Path, workers: int, quiet: bool
) -> dict[tuple[str, int, int], Path]:
    """The cached folder of every (lighting, task, seed), the missing ones rendered by
    ``workers`` processes (each folder appears whole or not at all, so they do not clash)."""
    from concurrent.futures import ProcessPoolExecutor

    def say(key: tuple[str, int, int]) -> None:
        if not quiet:
            print(f"job folder: task {key[1]} seed {key[2]} {key[0]}", flush=True)

    if workers == 1:
        folders = {}
        for key in keys:
            say(key)
            folders[key] = job_folder(out, key[1], key[2], key[0], cell)
        return folders
    with ProcessPoolExecutor(workers) as pool:
        futures = {key: pool.submit(_job_folder_in_worker, out, key, cell_path) for key in keys}
        folders = {}
        for key, future in futures.items():
            folders[key] = future.result()
            say(key)
        return folders


def _job_folder_in_worker(out: Path, key: tuple[str, int, int], cell_path: Path) -> Path:
    from mlmd.config import load_cell_config

    lighting, task, seed = key
    return job_folder(out, task, seed, lighting, load_cell_config(cell_path))


# --------------------------------------------------------------------------- one method's cell


@dataclass
class Setup:
    """A method's cell config, its built components and what had to be changed to run."""

    name: str
    cell: Any
    components: dict
    notes: list[str] = field(default_factory=list)
    task_given: bool = False


def method_cell(base: Path, method: str, args: argparse.Namespace, out: Path):
    """The cell config of ``method``: the base cell with its predictor and weights set."""
    data = yaml.safe_load(base.read_text())
    stages = data["stages"]
    stages["predictor"] = {"use": "vima_oneshot" if method == "vima" else "grounded"}
    size = "small" if method == "mlm_s" else "normal"
    weights = getattr(args, f"weights_{size}")
    if weights is not None:
        classifier = stages["classifier"]
        stages["classifier"] = {
            **classifier,
            "settings": {**(classifier.get("settings") or {}), "weights": str(weights)},
        }
    detector_weights = getattr(args, f"detector_weights_{size}")
    if detector_weights is not None:  # trained weights are the learned detector's
        stages["detector"] = {"use": "learned", "settings": {"weights": str(detector_weights)}}
    backend = stages["backend"]
    if args.backend_mode is not None and backend.get("use") == "drake_sim":
        backend["settings"] = {**(backend.get("settings") or {}), "mode": args.backend_mode}
    return cell_file(data, out / "cells" / f"{method}.yaml"), data


def cell_file(data: dict, path: Path):
    """Write a cell's YAML ``data`` to ``path`` and load it (``ConfigError`` names the key)."""
    from mlmd.config import load_cell_config

    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return load_cell_config(path)


def with_settings(data: dict, settings: Sequence[str]) -> dict:
    """A copy of a cell's YAML ``data`` with ``dotted.key=value`` settings applied (each
    value read as YAML: ``false``, ``2``, ``[1, 2]``); ``ValueError`` names a malformed one."""
    out = copy.deepcopy(data)
    for item in settings:
        key, sep, text = item.partition("=")
        parts = key.strip().split(".")
        if not sep or not all(parts):
            raise ValueError(f"--paired {item!r}: expected KEY=VALUE, e.g. jobs.detect_beside_classify=false")
        node = out
        for i, part in enumerate(parts[:-1]):
            child = node.setdefault(part, {})
            if child is None:
                child = node[part] = {}
            if not isinstance(child, dict):
                where = ".".join(parts[: i + 1])
                raise ValueError(f"--paired {item!r}: {where} is {child!r}, not a mapping")
            node = child
        node[parts[-1]] = yaml.safe_load(text)
    return out


def paired_setup(method: str, data: dict, settings: Sequence[str], out: Path, runs: Path) -> Setup:
    """The method's cell with ``settings`` applied, built: the other half of each pair."""
    twin = with_settings(data, settings)
    cell = cell_file(twin, out / "cells" / f"{method}-paired.yaml")
    return build_setup(f"{method}-paired", cell, twin, runs / f"{method}-paired")


def build_setup(name: str, cell, data: dict, state: Path) -> Setup:
    """Build the cell's components; stand in for what cannot be built, and say so."""
    from mlmd.config import ConfigError, load_cell_config
    from mlmd.plugins import Plugins
    from mlmd.runner import STAGE_KINDS

    plugins = Plugins.for_cell(cell)
    notes: list[str] = []
    detector = cell.stages.detector.use
    reason = None
    if detector not in plugins.components("detector"):
        reason = "is not installed"
    else:
        try:
            plugins.build(cell, "detector", state / "data")
        except ConfigError as exc:
            reason = f"cannot be built ({exc})"
    if reason is not None and detector != "opencv":
        notes.append(f"detector {detector!r} {reason}: ran the 'opencv' detector instead")
        data["stages"]["detector"] = {"use": "opencv"}
        fixed = state / "cell.yaml"
        fixed.parent.mkdir(parents=True, exist_ok=True)
        fixed.write_text(yaml.safe_dump(data, sort_keys=False))
        cell = load_cell_config(fixed)
        plugins = Plugins.for_cell(cell)
    components: dict = {}
    task_given = False
    for kinds in STAGE_KINDS.values():
        for kind in kinds:
            try:
                components[kind] = plugins.build(cell, kind, state / "data")
            except ConfigError as exc:
                if kind != "classifier":
                    raise
                notes.append(f"classifier not available ({exc}): the job's task was given instead")
                task_given = True
    for component in components.values():
        getattr(component, "activate", lambda: None)()
    return Setup(name, cell, components, notes, task_given)


# --------------------------------------------------------------------------- one job


@dataclass
class JobResult:
    task: int
    seed: int
    lighting: str
    moved: bool
    state: str
    reason: str
    success: bool
    goal_reached: bool | None
    eid_m: float | None
    stage_s: dict[str, float]
    # task -> whether its template reads this job's demo (every template tried, once the
    # demo was read); the reliability the task choice weighs a reading by
    readings: dict[int, bool] = field(default_factory=dict)
    # the classifier's own label (CLASSIFY's task and confidence), None where the job
    # named its task or stopped before
    classified_task: int | None = None
    classified_confidence: float | None = None


def run_job(
    setup: Setup, plugins, folder: Path, job_id: str, state: Path, keep_state: bool = True
) -> JobResult:
    """One job through the runner, judged by the folder's ground truth. Without
    ``keep_state`` a successful job's stored state is removed: it is about 10 MB (key
    frames, the scene), a run of the issue's size would hold 20 GB, and the failures are
    what is read again."""
    from mlmd_plugins.synthetic.truth import GroundTruth, placement_error, succeeded

    from mlmd.jobfiles import JobStore
    from mlmd.journal import Journal
    from mlmd.machine import State
    from mlmd.runner import JobRunner

    truth = GroundTruth.load(folder / "ground_truth.json")
    journal = Journal(state / "journal.db")
    store = JobStore(state / "jobs")
    try:
        shutil.copytree(folder, store.input_folder(job_id))
        request: dict[str, Any] = yaml.safe_load((folder / "job.yaml").read_text()) or {}
        if setup.task_given:
            request["task"] = truth.task
        journal.create_job(job_id, "bench", {**request, "name": job_id})
        runner = JobRunner(setup.cell, plugins, journal, store, setup.components)
        final_state = runner.run_to_rest(job_id)
        readings = template_readings(
            plugins, store, job_id, runner.request(job_id), setup.components["detector"]
        )
        record = journal.get(job_id)
        stage_s: dict[str, float] = {}
        goal = None
        classified: dict = {}
        for t in journal.transitions(job_id):
            if t.from_state is not None and "elapsed_s" in t.data:
                stage_s[str(t.from_state)] = stage_s.get(str(t.from_state), 0.0) + float(t.data["elapsed_s"])
            if "goal_reached" in t.data:
                goal = t.data["goal_reached"]
            if t.from_state == State.CLASSIFY and "confidence" in t.data and not setup.task_given:
                classified = t.data
        success, eid = False, None
        if final_state == State.DONE:
            scene = store.load_stage(job_id, State.DETECT)
            report = store.load_stage(job_id, State.EXECUTE)
            plan = store.load_stage(job_id, State.PLAN)
            final, releases = outcome_in_truth(truth, scene, report, plan)
            success = succeeded(truth, final, releases)
            error = placement_error(truth, final)
            eid = None if math.isnan(error) else error
        if success and not keep_state:
            shutil.rmtree(store.folder(job_id), ignore_errors=True)
        return JobResult(
            truth.task,
            truth.seed,
            truth.lighting,
            truth.scene_moved,
            str(final_state),
            record.reason,
            success,
            goal,
            eid,
            stage_s,
            readings,
            classified.get("task"),
            classified.get("confidence"),
        )
    finally:
        journal.close()


def template_readings(plugins, store, job_id: str, job, detector) -> dict[int, bool]:
    """Whether each registered task template reads the job's demo as observed, its pause
    frames detected (empty when the job stopped before its demo and scene were read). A
    template that reads it but cannot tell two scene objects apart (``NeedsOperator``)
    reads it: the job would wait for the operator, not refuse."""
    from mlmd.components import NeedsOperator, StageError
    from mlmd.machine import State
    from mlmd.runner import OBSERVED, detecting, read_pauses

    try:
        observed = store.load_stage(job_id, OBSERVED)
        scene = store.load_stage(job_id, State.DETECT)
    except KeyError:
        return {}
    with detecting(detector) as pool:  # the detector's workers, as a job uses them
        observed = read_pauses(observed, detector, scene.capture, pool)
    readings = {}
    for task, template in sorted(plugins.task_templates().items()):
        try:
            template.fill(observed, scene, job)
            readings[task] = True
        except NeedsOperator:
            readings[task] = True
        except StageError:
            readings[task] = False
    return readings


def match_detections(truth, scene) -> dict[int, int]:
    """Detected index -> the truth's object id: same class, nearest, within MATCH_RADIUS_M."""
    objects = truth.current_scene.objects
    pairs = sorted(
        (math.dist(d.position[:2], o.position[:2]), i, o.id)
        for i, d in enumerate(scene.objects)
        for o in objects
        if o.class_name == d.class_name
    )
    out: dict[int, int] = {}
    for dist, i, ident in pairs:
        if dist <= MATCH_RADIUS_M and i not in out and ident not in out.values():
            out[i] = ident
    return out


def outcome_in_truth(truth, scene, report, plan) -> tuple[dict, list]:
    """Where each matched object ends in the synthetic world and where the robot put objects
    down, in order, by truth id: (x, y, yaw).

    The simulation is built from the detections, so it moves each object as detected: a
    container stays at its detected place, a part lands where the cup would put the
    detected part. In the true world the robot's motion is the same but the cup holds the
    true part, whose centre is off the detected one by the detection error: it lands off
    the simulated place by that error, turned as the part turned. Judged in the simulation's
    own frame, every placement would be as exact as the planner and the EID blind to the
    detector. An object the robot did not touch ends where it truly is.

    Each grasp of the ``plan`` is checked against the true part: where the cup comes down
    off its true outline (a detection or calibration error larger than the part), it picks
    nothing and the part stays where it truly was, whatever the simulation did."""
    from mlmd.goals import point_in_polygon
    from mlmd.model import Move

    ids = match_detections(truth, scene)

    def in_truth(i: int, pose) -> tuple[float, float, float]:
        detected, true = scene.objects[i], truth.current_scene.by_id(ids[i])
        turn = pose.yaw() - detected.yaw
        ex, ey = true.position[0] - detected.position[0], true.position[1] - detected.position[1]
        c, s = math.cos(turn), math.sin(turn)
        return (pose.position[0] + c * ex - s * ey, pose.position[1] + s * ex + c * ey, true.yaw + turn)

    now = {o.id: (o.position[0], o.position[1], o.yaw) for o in truth.current_scene.objects}
    pending = list(report.releases)  # the simulation's put-downs, in step order
    releases, missed = [], set()
    for move in plan.items:
        if not isinstance(move, Move) or move.phase != "grasp" or move.tcp_positions is None:
            continue
        i = plan.steps[move.step_index].object_index
        released = pending.pop(0)[1] if pending and pending[0][0] == i else None
        if i not in ids:
            continue
        ident = ids[i]
        x, y, yaw = now[ident]
        outline = truth.current_scene.by_id(ident).placed().moved(x, y, yaw).outline()
        if ident in missed or not point_in_polygon(move.tcp_positions[-1][:2], outline):
            missed.add(ident)  # the cup comes down beside the part: it stays
        elif released is not None:
            now[ident] = in_truth(i, released)
            releases.append((ident, now[ident]))
    final = {ids[i]: in_truth(i, p) for i, p in report.final_poses.items() if i in ids}
    return {**final, **{ident: now[ident] for ident in missed}}, releases


# --------------------------------------------------------------------------- the run


def run(args: argparse.Namespace) -> int:
    """Run the benchmark; write the Markdown report, the chart and the JSON."""
    from mlmd_plugins.synthetic import default_cell_path

    from mlmd.config import ConfigError, load_cell_config

    try:
        tasks = [int(t) for t in args.tasks.split(",")]
        lightings = [s.strip() for s in args.lighting.split(",")]
        methods = [m.strip() for m in args.methods.split(",")]
    except ValueError:
        print("mlmd bench tasks: --tasks takes comma-separated numbers", file=sys.stderr)
        return 2
    bad = [t for t in tasks if t not in TASKS] + [s for s in lightings if s not in LIGHTINGS]
    bad += [m for m in methods if m not in METHODS]
    if bad or args.jobs < 1:
        print(f"mlmd bench tasks: unknown {bad} or --jobs < 1", file=sys.stderr)
        return 2
    if args.against is not None and args.paired:
        print("mlmd bench tasks: --against and --paired each make the pairs; give one", file=sys.stderr)
        return 2
    from mlmd.logs import configure_logging

    configure_logging("warning")  # the runner's per-stage lines would drown the progress
    base = args.cell or default_cell_path()
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    try:
        base_cell = load_cell_config(base)
    except ConfigError as exc:
        print(f"mlmd bench tasks: {exc}", file=sys.stderr)
        return 2
    started = time.time()
    keys = [
        (lighting, task, seed)
        for lighting in lightings
        for task in tasks
        for seed in range(args.seed, args.seed + args.jobs)
    ]
    folders = job_folders(out, keys, base_cell, base, max(1, args.workers), args.quiet)
    if args.prepare:
        print(f"mlmd bench tasks: {len(folders)} job folders ready under {out / 'jobs'}")
        return 0
    results: dict[str, list[JobResult]] = {}
    notes: dict[str, list[str]] = {}
    runs = out / "runs" / time.strftime("%Y%m%d-%H%M%S")
    paired: dict[str, list[JobResult]] = {}
    pair_label = list(args.paired)
    stolen: dict[str, float | None] = {}
    speed: dict[str, list[float]] = {}
    for method in methods:
        other = None
        speed[method] = [round(python_speed(), 1)]
        ticks = cpu_ticks()
        try:
            cell, data = method_cell(base, method, args, out)
            setup = build_setup(method, cell, data, runs / method)
            twin = paired_setup(method, data, args.paired, out, runs) if args.paired else None
            if args.against is not None:
                from .against import OtherCheckout

                other = OtherCheckout(args.against, method, args, out, runs)
                pair_label = [other.label]
        except (ConfigError, ValueError, RuntimeError) as exc:
            print(f"mlmd bench tasks: {METHODS[method]}: {exc}", file=sys.stderr)
            return 2
        notes[method] = setup.notes
        runs_of = [(_runs_with(setup), results.setdefault(method, []), "")]
        if twin is not None:
            runs_of.append((_runs_with(twin), paired.setdefault(method, []), "-paired"))
        if other is not None:
            runs_of.append((other.run, paired.setdefault(method, []), "-against"))
        try:
            for i, ((lighting, task, seed), folder) in enumerate(folders.items()):
                # in pairs, the order alternates, so that neither side always goes first
                for run, into, suffix in runs_of if i % 2 == 0 else runs_of[::-1]:
                    job_id = f"{method}{suffix}-{lighting}-t{task}-s{seed:04d}"
                    r = run(folder, job_id, runs / f"{method}{suffix}", args.keep_jobs)
                    into.append(r)
                    if not args.quiet:
                        verdict = "success" if r.success else f"fail ({r.state}: {r.reason[:100]})"
                        name = METHODS[method] + (" paired" if suffix else "")
                        print(f"{name:14} task {task} seed {seed} {lighting}: {verdict}", flush=True)
        finally:
            for run_setup in (setup, twin):
                for component in run_setup.components.values() if run_setup is not None else ():
                    getattr(component, "deactivate", lambda: None)()
            if other is not None:
                other.close()
        # the hypervisor's share of the CPU while this method ran: it moves every time
        stolen[method] = steal_since(ticks)
        speed[method].append(round(python_speed(), 1))

    summary = summarise(results, tasks, lightings)
    meta = {
        "machine": machine_facts(),
        "cpu_steal": stolen,
        "python_speed_before_after": speed,
        "jobs_per_task_and_lighting": args.jobs,
        "first_seed": args.seed,
        "cell": str(base),
        "notes": notes,
        "wall_s": round(time.time() - started, 1),
        "command": (
            f"mlmd bench tasks --jobs {args.jobs} --seed {args.seed} --tasks {args.tasks} "
            f"--lighting {args.lighting} --methods {args.methods} --out {args.out}"
            + (f" --backend-mode {args.backend_mode}" if args.backend_mode else "")
            + "".join(
                f" --{flag.replace('_', '-')} {getattr(args, flag)}"
                for flag in (
                    "cell",
                    "weights_small",
                    "weights_normal",
                    "detector_weights_small",
                    "detector_weights_normal",
                )
                if getattr(args, flag) is not None
            )
            + "".join(f" --paired {item}" for item in args.paired)
            + (f" --against {args.against}" if args.against is not None else "")
        ),
        "backend_mode": args.backend_mode or "the cell's",
    }
    from .report import write_chart, write_markdown

    whole = overall(results)
    pairs = {m: compare_pairs(results[m], rs, pair_label) for m, rs in paired.items()}
    chart = write_chart(summary, out / "bench_tasks.png")
    report = write_markdown(summary, meta, out / "bench_tasks.md", chart, whole, pairs)
    payload = {
        "meta": meta,
        "summary": summary,
        "overall": whole,
        "jobs": {m: [r.__dict__ for r in rs] for m, rs in results.items()},
    }
    if paired:
        payload["paired"] = {m: {**pairs[m], "jobs": [r.__dict__ for r in rs]} for m, rs in paired.items()}
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(payload, indent=1))
    print(f"report {report}, chart {chart}" + (f", json {args.json}" if args.json else ""))
    return 0


def _runs_with(setup: Setup):
    """Run a job (folder, job id, state dir, keep its state) with ``setup`` in this process."""
    from mlmd.plugins import Plugins

    plugins = Plugins.for_cell(setup.cell)

    def run(folder: Path, job_id: str, state: Path, keep_state: bool) -> JobResult:
        return run_job(setup, plugins, folder, job_id, state, keep_state=keep_state)

    return run


def _median_ms(values: Sequence[float]) -> float | None:
    return round(1000.0 * statistics.median(values), 1) if values else None


def summarise(results: Mapping[str, list[JobResult]], tasks: Sequence[int], lightings: Sequence[str]) -> dict:
    """Per method, lighting and task: jobs, success rate, goal_reached rate, EID, stage times."""
    out: dict = {}
    for method, rs in results.items():
        out[method] = {}
        for lighting in lightings:
            out[method][lighting] = {}
            for task in tasks:
                mine = [r for r in rs if r.task == task and r.lighting == lighting]
                if not mine:
                    continue
                eids = [r.eid_m for r in mine if r.eid_m is not None]
                failures: dict[str, int] = {}
                for r in mine:
                    if not r.success:
                        key = f"{r.state}: {r.reason.split(':')[0][:80]}" if r.reason else r.state
                        failures[key] = failures.get(key, 0) + 1
                out[method][lighting][str(task)] = {
                    "jobs": len(mine),
                    "success_rate": sum(r.success for r in mine) / len(mine),
                    "goal_reached_rate": sum(bool(r.goal_reached) for r in mine) / len(mine),
                    "held_rate": sum(r.state == "CONFIRM_TASK" for r in mine) / len(mine),
                    "moved_jobs": sum(r.moved for r in mine),
                    "eid_mm": round(1000.0 * float(np.mean(eids)), 2) if eids else None,
                    "stage_ms": {
                        s: _median_ms([r.stage_s[s] for r in mine if s in r.stage_s]) for s in STAGES
                    },
                    "before_execution_ms": _median_ms(before_execution(mine)),
                    "failures": failures,
                    "template_reads": _read_rates(mine),
                    "classifier_right_rate": _classifier_right(mine),
                }
    return out


def _classifier_right(results: Sequence[JobResult]) -> float | None:
    """The share of these jobs whose classifier label has the demo's video type (tasks 1 and
    3 share one, told apart by the job's nouns afterwards); None where none was classified."""
    read = [r for r in results if r.classified_task is not None]
    if not read:
        return None
    right = sum(video_type_of_task(r.classified_task) == video_type_of_task(r.task) for r in read)
    return right / len(read)


def compare_pairs(base: Sequence[JobResult], other: Sequence[JobResult], settings: Sequence[str]) -> dict:
    """Each job run as the method's cell says and with ``settings``: per task and lighting
    and over every job, the medians before execution of the pairs where both got through
    PLAN, and the median of each pair's difference (``settings`` less the cell's; ms)."""

    def one(pairs: list[tuple[JobResult, JobResult]]) -> dict:
        timed = [(before_execution([a]), before_execution([b])) for a, b in pairs]
        both = [(ta[0], tb[0]) for ta, tb in timed if ta and tb]
        mine, theirs = [a for a, _ in both], [b for _, b in both]
        return {
            "pairs": len(both),
            "before_execution_ms": _median_ms(mine),
            "paired_before_execution_ms": _median_ms(theirs),
            "median_difference_ms": _median_ms([b - a for a, b in zip(mine, theirs, strict=True)]),
            "success": sum(a.success for a, _ in pairs),
            "paired_success": sum(b.success for _, b in pairs),
            "jobs": len(pairs),
        }

    pairs = list(zip(base, other, strict=True))
    cells: dict = {}
    for a, b in pairs:
        cells.setdefault(a.lighting, {}).setdefault(str(a.task), []).append((a, b))
    return {
        "settings": list(settings),
        "by_cell": {lt: {t: one(ps) for t, ps in by.items()} for lt, by in cells.items()},
        "overall": one(pairs),
    }


def before_execution(results: Sequence[JobResult]) -> list[float]:
    """Seconds each done job took before EXECUTE: decode, classify, detect, prompt, plan."""
    return [sum(r.stage_s.get(s, 0.0) for s in STAGES[:-1]) for r in results if r.state in ("done", "DONE")]


def overall(results: Mapping[str, list[JobResult]]) -> dict:
    """Per method, over every task and lighting: the success rate and the whole job's time
    before execution (median and 90th percentile over the done jobs: the issue's 300 ms)."""
    out = {}
    for method, rs in results.items():
        before = before_execution(rs)
        p90 = float(np.percentile(before, 90, method="lower")) if before else None
        out[method] = {
            "jobs": len(rs),
            "success_rate": sum(r.success for r in rs) / len(rs) if rs else 0.0,
            "before_execution_ms": _median_ms(before),
            "before_execution_p90_ms": None if p90 is None else round(1000.0 * p90, 1),
        }
    return out


def _read_rates(results: Sequence[JobResult]) -> dict[str, float]:
    """Per task template, the share of these jobs' demos it reads (of those read at all)."""
    read = [r.readings for r in results if r.readings]
    templates = sorted({t for rs in read for t in rs})
    return {str(t): round(sum(rs.get(t, False) for rs in read) / len(read), 4) for t in templates}
