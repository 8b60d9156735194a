"""The report of ``mlmd bench tasks``: Table IV in Markdown, and a bar chart PNG."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from mlmd.model import TASKS

METHOD_NAMES = {"vima": "VIMA one-shot", "mlm_s": "MLM(S)", "mlm_n": "MLM(N)"}
PAPER = {1: (68, 88, 96), 2: (68, 80, 96), 3: (64, 68, 92), 4: (72, 72, 84), 5: (0, 68, 80), 6: (36, 64, 76)}
PAPER_COLUMN = {"vima": 0, "mlm_s": 1, "mlm_n": 2}


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{100.0 * value:.0f}%"


def _machine(facts: Mapping) -> str:
    load = (facts.get("load_average") or [0.0])[0]
    return f"{facts.get('cpu')}, {facts.get('cores')} cores, Python {facts.get('python')}, load {load:.2f}"


def _cells(summary: Mapping, method: str, lighting: str, task: int) -> Mapping | None:
    return summary.get(method, {}).get(lighting, {}).get(str(task))


def write_markdown(
    summary: Mapping,
    meta: Mapping,
    path: Path,
    chart: Path | None,
    whole: Mapping | None = None,
    pairs: Mapping | None = None,
) -> Path:
    """Write the Markdown report: success per task, EID, stage times, failures, notes;
    ``whole``: each method's figures over every job (:func:`bench.overall`); ``pairs``:
    each method's jobs run again with other settings (:func:`bench.compare_pairs`)."""
    methods = list(summary)
    lightings = sorted({lt for m in summary.values() for lt in m}, key=lambda s: s != "bright")
    tasks = sorted({int(t) for m in summary.values() for lt in m.values() for t in lt})
    lines = [
        "# mlmd bench tasks: the paper's Table IV in the simulated cell",
        "",
        f"{meta['jobs_per_task_and_lighting']} jobs per task and lighting (seeds from {meta['first_seed']}), "
        f"each a full pipeline from a synthetic demo video and RGB-D scene to execution in drake_sim; "
        "success and EID judged by the synthetic ground truth, where the true parts land (the "
        "simulated place off by each part's detection error) against where the containers truly are. "
        "Wall time "
        f"{meta['wall_s']} s. Command: `{meta['command']}`."
        + (f" Machine: {_machine(meta['machine'])}." if meta.get("machine") else ""),
        "",
    ]
    header = ["task"] + [f"{METHOD_NAMES[m]} {lt}" for m in methods for lt in lightings]

    def table(title: str, rows: list[int], first, value) -> None:
        """One row per task, one column per method and lighting: ``value(cell, method)``."""
        lines.extend([title, "", "| " + " | ".join(header) + " |", "|" + "---|" * len(header)])
        for task in rows:
            row = [first(task)]
            for m in methods:
                for lt in lightings:
                    c = _cells(summary, m, lt, task)
                    row.append("-" if c is None else value(c, m, task))
            lines.append("| " + " | ".join(row) + " |")
        lines.append("")

    def named(task: int) -> str:
        return f"{task} {TASKS[task].replace('_', ' ')}"

    table(
        "## Success rate (ground truth), with the paper's figure (VIMA-Bench) in brackets",
        tasks,
        named,
        lambda c, m, task: f"{_pct(c['success_rate'])} ({PAPER[task][PAPER_COLUMN[m]]}%)",
    )
    table(
        "## Held for the operator (an unsure classification waits at CONFIRM_TASK; counted as failed above)",
        tasks,
        str,
        lambda c, m, task: _pct(c.get("held_rate")),
    )
    table(
        "## The classifier's own label of the demo's video type (before the templates settle an unsure one)",
        tasks,
        str,
        lambda c, m, task: _pct(c.get("classifier_right_rate")),
    )
    table("## The task template's own goal_reached (for comparison)", tasks, str,
          lambda c, m, task: _pct(c["goal_reached_rate"]))  # fmt: skip
    table(
        "## EID (eq. 3, mm; paper Figure 7) for tasks 1 and 5",
        [t for t in tasks if t in (1, 5)],
        str,
        lambda c, m, task: "-" if c["eid_mm"] is None else f"{c['eid_mm']:.2f}",
    )
    lines += ["## Median time per stage (ms; Table VII), successful pipelines up to PLAN", ""]
    stages = ["CLASSIFY", "DETECT", "PROMPT", "PLAN", "EXECUTE"]
    lines += ["| method | lighting | task | " + " | ".join(stages) + " | before execution |"]
    lines += ["|" + "---|" * (len(stages) + 4)]
    for m in methods:
        for lt in lightings:
            for task in tasks:
                c = _cells(summary, m, lt, task)
                if c is None:
                    continue
                times = [("-" if c["stage_ms"].get(s) is None else f"{c['stage_ms'][s]:.0f}") for s in stages]
                total = "-" if c["before_execution_ms"] is None else f"{c['before_execution_ms']:.0f}"
                lines.append(f"| {METHOD_NAMES[m]} | {lt} | {task} | " + " | ".join(times) + f" | {total} |")
    if whole:
        lines += ["", "## Every job of a method: success and the whole job before execution", ""]
        lines += [
            "| method | jobs | success | before execution, median (ms) | 90th percentile (ms) "
            "| CPU stolen by the hypervisor | machine speed before / after (k loops/s) |"
        ]
        lines += ["|---|---|---|---|---|---|---|"]
        stolen = meta.get("cpu_steal") or {}
        speed = meta.get("python_speed_before_after") or {}
        for m, w in whole.items():
            gauge = " / ".join(f"{v:.1f}" for v in speed.get(m, [])) or "-"
            lines.append(
                f"| {METHOD_NAMES[m]} | {w['jobs']} | {_pct(w['success_rate'])} | "
                f"{w['before_execution_ms']} | {w['before_execution_p90_ms']} | "
                f"{_pct(stolen.get(m))} | {gauge} |"
            )
    lines += _readings_table(summary, methods, lightings, tasks)
    lines += _pairs_table(pairs or {})
    lines += ["", "## Why jobs failed", ""]
    for m in methods:
        for lt in lightings:
            for task in tasks:
                c = _cells(summary, m, lt, task)
                for reason, n in (c or {}).get("failures", {}).items():
                    lines.append(f"- {METHOD_NAMES[m]}, {lt}, task {task}: {n} x {reason}")
    lines += ["", "## Notes", ""]
    for m, notes in meta["notes"].items():
        for note in notes:
            lines.append(f"- {METHOD_NAMES[m]}: {note}")
    lines += [
        "- The issue's figure needs at least 50 jobs per task and lighting: "
        "`mlmd bench tasks --jobs 50 --json bench_tasks/bench_tasks.json` (job folders are cached "
        "in `--out` and reused by every method and later runs).",
    ]
    if chart is not None:
        lines += ["", f"![success per task]({chart.name})"]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n")
    return path


def _readings_table(summary: Mapping, methods: list, lightings: list, tasks: list) -> list[str]:
    """Which templates read which tasks' demos: the reliability the task choice assumes."""
    cells = [c for m in summary.values() for lt in m.values() for c in lt.values()]
    templates = sorted({int(t) for c in cells for t in c.get("template_reads", {})})
    if not templates:
        return []
    lines = [
        "",
        "## Share of demos each task template reads (every template tried on each read demo)",
        "",
        "| method | lighting | demo of task | " + " | ".join(f"template {t}" for t in templates) + " |",
        "|" + "---|" * (len(templates) + 3),
    ]
    for m in methods:
        for lt in lightings:
            for task in tasks:
                reads = (_cells(summary, m, lt, task) or {}).get("template_reads", {})
                if reads:
                    row = [_pct(reads.get(str(t))) for t in templates]
                    lines.append(f"| {METHOD_NAMES[m]} | {lt} | {task} | " + " | ".join(row) + " |")
    return lines


def _pairs_table(pairs: Mapping) -> list[str]:
    """Each job run twice, as the cell says and with other settings, in alternating order."""
    if not pairs:
        return []
    settings = ", ".join(f"`{s}`" for s in next(iter(pairs.values()))["settings"])
    lines = [
        "",
        f"## Paired: every job also run with {settings}",
        "",
        "Medians before execution (ms) of the pairs where both got through PLAN, and the "
        "median of each pair's difference (paired less the cell's): the two runs of a job "
        "follow each other, so the machine's drift falls out of the difference.",
        "",
        "| method | lighting | task | pairs | the cell's | paired | median difference "
        "| success: the cell's / paired |",
        "|---|---|---|---|---|---|---|---|",
    ]

    def row(method: str, lighting: str, task: str, c: Mapping) -> str:
        return (
            f"| {METHOD_NAMES[method]} | {lighting} | {task} | {c['pairs']} | {c['before_execution_ms']} | "
            f"{c['paired_before_execution_ms']} | {c['median_difference_ms']} | "
            f"{c['success']} / {c['paired_success']} of {c['jobs']} |"
        )

    for method, p in pairs.items():
        for lighting, by_task in p["by_cell"].items():
            lines += [row(method, lighting, task, c) for task, c in by_task.items()]
        lines.append(row(method, "all", "all", p["overall"]))
    return lines


def write_chart(summary: Mapping, path: Path) -> Path:
    """A grouped bar chart: success per task, one bar per method, one panel per lighting."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = list(summary)
    lightings = sorted({lt for m in summary.values() for lt in m}, key=lambda s: s != "bright")
    tasks = sorted({int(t) for m in summary.values() for lt in m.values() for t in lt})
    fig, axes = plt.subplots(1, len(lightings), figsize=(6 * len(lightings), 4), squeeze=False)
    width = 0.8 / max(1, len(methods))
    for ax, lt in zip(axes[0], lightings, strict=True):
        for k, m in enumerate(methods):
            values = [100.0 * (_cells(summary, m, lt, t) or {}).get("success_rate", 0.0) for t in tasks]
            ax.bar(
                [t + (k - (len(methods) - 1) / 2) * width for t in tasks],
                values,
                width,
                label=METHOD_NAMES[m],
            )
        ax.set_title(f"{lt}")
        ax.set_xticks(tasks)
        ax.set_xlabel("task")
        ax.set_ylabel("success (%)")
        ax.set_ylim(0, 105)
        ax.legend(loc="lower left", fontsize=8)
    fig.suptitle("mlmd bench tasks: success per task (synthetic ground truth)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
