"""`mlmd bench plan` and the plugin's registrations."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import mlmd_plugins.drake as drake_plugin
from mlmd_plugins.drake import bench
from mlmd_plugins.drake.scenes import default_cell

from mlmd.components import MotionPlanner, RobotBackend
from mlmd.plugins import Plugins, replace_stage


def test_plugin_registers_planner_backend_and_command(tmp_path):
    plugins = Plugins(modules=[drake_plugin], entry_points=False)
    assert "drake" in plugins.components("planner")
    assert "drake_sim" in plugins.components("backend")
    assert ("bench", "plan") in [c.path for c in plugins.commands()]
    cell = replace_stage(replace_stage(default_cell(), "planner", "drake"), "backend", "drake_sim")
    assert isinstance(plugins.build(cell, "planner", tmp_path), MotionPlanner)
    assert isinstance(plugins.build(cell, "backend", tmp_path), RobotBackend)


def test_bench_plan_writes_its_figures(tmp_path: Path, capsys):
    parser = argparse.ArgumentParser()
    bench.setup(parser)
    out = tmp_path / "bench.json"
    args = parser.parse_args(["--scenes", "3", "--dragged", "2", "--json", str(out)])
    assert bench.run(args) == 0
    result = json.loads(out.read_text())
    assert result["machine"]["cpus"] >= 1
    assert result["jobs_planned"] + result["jobs_failed"] == 3
    assert 0.0 <= result["ik"]["success_rate"] <= 1.0
    # the IRB120 has a closed form: it solves every target, no program is needed
    ik = result["ik"]
    assert ik["closed_form_solved"] == round(ik["targets"] * ik["success_rate"]) > 0
    assert ik["programs_solved"] == 0 and ik["newton_solved"] == 0
    # two parts a scene: per-step time is half the per-job time, job by job
    for job in result["jobs"]:
        assert job["steps"] == 2
        assert abs(job["per_step_s"] * 2 - job["plan_s"]) < 1e-12
        assert job["trajectory_s"] > 1.0
    assert "plan per job: median" in capsys.readouterr().out
