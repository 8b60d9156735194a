"""``mlmd bench plan``: the Drake planner over random reachable scenes.

Measures, per scene: the job's planning time (IK, paths, timing, checks; the planner is
configured once beforehand, as the daemon does), its steps, the trajectory duration,
and every IK target's success and time. Prints a summary; ``--json PATH`` saves it with
the per-scene figures, the machine and the settings.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from pathlib import Path


def setup(parser) -> None:
    parser.add_argument("--scenes", type=int, default=40, help="random scenes to plan (default 40)")
    parser.add_argument("--dragged", type=int, default=1, help="parts per scene, one step each (default 1)")
    parser.add_argument("--containers", type=int, default=1, help="containers per scene (default 1)")
    parser.add_argument("--seed", type=int, default=0, help="random seed of the scenes")
    parser.add_argument("--config", type=Path, default=None, help="cell config (default: the simulated cell)")
    parser.add_argument("--json", type=Path, default=None, metavar="PATH", help="write the results as JSON")


def _stats(values: list[float]) -> dict[str, float]:
    if not values:
        return {}
    ordered = sorted(values)
    return {
        "median": statistics.median(ordered),
        "mean": statistics.fmean(ordered),
        "p90": ordered[min(len(ordered) - 1, int(0.9 * len(ordered)))],
        "max": ordered[-1],
    }


def benchmark(scenes: int, dragged: int, containers: int, seed: int, config: Path | None = None) -> dict:
    """Plan ``scenes`` random scenes and return the figures (times in seconds)."""
    import dataclasses

    import numpy as np
    from mlmd_plugins.drake.planner import DrakePlanner
    from mlmd_plugins.drake.scenes import default_cell, into_containers, random_scene

    from mlmd.components import ComponentContext, StageError
    from mlmd.config import load_cell_config

    cell = load_cell_config(config) if config else default_cell()
    settings = dict(cell.stages.planner.settings) if cell.stages.planner.use == "drake" else {}
    planner = DrakePlanner(ComponentContext(cell, settings, Path("."), "drake"))
    t0 = time.perf_counter()
    planner.configure()
    configure_s = time.perf_counter() - t0
    rng = np.random.default_rng(seed)
    jobs, failures = [], []
    for k in range(scenes):
        scene = random_scene(cell, rng, dragged=dragged, containers=containers)
        actions = into_containers(scene)
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            plan = planner.plan(actions, scene)
        except StageError as exc:
            failures.append({"scene": k, "reason": str(exc)})
            continue
        elapsed, cpu = time.perf_counter() - t0, time.process_time() - c0
        jobs.append(
            {
                "scene": k,
                "steps": len(actions.steps),
                "plan_s": elapsed,
                "plan_cpu_s": cpu,  # this process's CPU time: less sensitive to a busy machine
                "per_step_s": elapsed / len(actions.steps),
                "trajectory_s": plan.duration,
                "min_clearance_m": plan.checks["min_clearance_m"],
                "phases_s": plan.checks["timings_s"],
            }
        )
    targets = planner.ik.targets
    return {
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "python": platform.python_version(),
        },
        "settings": {
            "cell": cell.name,
            "speed_scale": cell.robot.speed_scale,
            "planner": dataclasses.asdict(planner.options),
            "scenes": scenes,
            "dragged": dragged,
            "containers": containers,
            "seed": seed,
        },
        "configure_s": configure_s,
        "jobs_planned": len(jobs),
        "jobs_failed": len(failures),
        "failures": failures,
        "ik": {
            "targets": len(targets),
            "success_rate": (sum(ok for ok, _ in targets) / len(targets)) if targets else None,
            "time_per_target_s": _stats([t for _, t in targets]),
            "programs_solved": planner.ik.solves,
            "time_per_program_s": planner.ik.solve_time_s / max(1, planner.ik.solves),
            "newton_solved": planner.ik.newton_solves,
            "closed_form_solved": planner.ik.closed_form_solves,
        },
        "plan_per_job_s": _stats([j["plan_s"] for j in jobs]),
        "plan_per_step_s": _stats([j["per_step_s"] for j in jobs]),
        "plan_cpu_per_job_s": _stats([j["plan_cpu_s"] for j in jobs]),
        "load_average": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "trajectory_per_job_s": _stats([j["trajectory_s"] for j in jobs]),
        "trajectory_per_step_s": _stats([j["trajectory_s"] / j["steps"] for j in jobs]),
        "min_clearance_m": min((j["min_clearance_m"] for j in jobs), default=None),
        "jobs": jobs,
    }


def run(args) -> int:
    result = benchmark(args.scenes, args.dragged, args.containers, args.seed, args.config)
    ms = lambda s: f"{1e3 * s:.1f} ms"  # noqa: E731
    m, ik = result["machine"], result["ik"]
    print(f"machine: {m['cpus']} CPUs, {m['processor']}, {m['platform']}")
    print(
        f"scenes: {args.scenes} x ({args.dragged} parts, {args.containers} containers), seed {args.seed}; "
        f"speed scale {result['settings']['speed_scale']}"
    )
    print(
        f"planned {result['jobs_planned']}, failed {result['jobs_failed']}; "
        f"configure {ms(result['configure_s'])}"
    )
    if ik["targets"]:
        t = ik["time_per_target_s"]
        print(
            f"IK: {ik['targets']} targets, success {100 * ik['success_rate']:.1f}%, "
            f"median {ms(t['median'])} per target, {ms(ik['time_per_program_s'])} per SNOPT solve, "
            f"{ik['closed_form_solved']} solved in closed form, {ik['newton_solved']} by Newton steps"
        )
    rows = (
        ("plan_per_job_s", "plan per job"),
        ("plan_per_step_s", "plan per step"),
        ("plan_cpu_per_job_s", "plan per job, CPU time"),
    )
    for key, label in rows:
        if result[key]:
            s = result[key]
            print(f"{label}: median {ms(s['median'])}, p90 {ms(s['p90'])}, max {ms(s['max'])}")
    if result["load_average"] is not None:
        print(f"load average (1 min) at the end: {result['load_average']:.2f}")
    if result["trajectory_per_step_s"]:
        print(f"trajectory per step: median {result['trajectory_per_step_s']['median']:.2f} s")
    for failure in result["failures"][:5]:
        print(f"failed scene {failure['scene']}: {failure['reason']}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
        print(f"wrote {args.json}")
    return 0 if result["jobs_planned"] else 1
