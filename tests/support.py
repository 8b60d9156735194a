"""Helpers shared by the tests: the test cell's configs and job folders, entry points."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import yaml

TESTS = Path(__file__).resolve().parent
REPO = TESTS.parent
CELLFAKES = TESTS / "cellfakes"


def install_entry_point(site: Path, dist: str, entry_points: dict[str, str]) -> Path:
    """Make ``site`` hold a minimal installed distribution declaring ``mlmd`` entry points,
    as pip would leave it: importlib.metadata then finds it on sys.path."""
    info = site / f"{dist.replace('-', '_')}-0.0.1.dist-info"  # the wheel spec: no "-" in the name
    info.mkdir(parents=True, exist_ok=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: 0.0.1\n")
    lines = "\n".join(f"{name} = {module}" for name, module in entry_points.items())
    (info / "entry_points.txt").write_text(f"[mlmd]\n{lines}\n")
    return site


TEST_STAGES = {
    "demo_source": {"use": "test_text"},
    "scene_source": {"use": "test_blank"},
    "classifier": {"use": "test_text"},
    "detector": {"use": "test_one"},
    "predictor": {"use": "test_straight"},
    "planner": {"use": "test_slow"},
    "backend": {"use": "test_recording"},
}


def write_test_config(path: Path, state_dir: Path | None = None, **jobs: object) -> Path:
    """A cell config like the embedded one but served by the test cell's components."""
    data = yaml.safe_load((REPO / "cell_configs" / "sim_cell.yaml").read_text())
    data["name"] = "test-cell"
    data["stages"] = TEST_STAGES
    data["jobs"] = {"inbox_settle_s": 0.5, **jobs}
    data["disable_plugins"] = ["tasks"]  # the test cell brings its own task templates
    if state_dir is not None:
        data["daemon"] = {"state_dir": str(state_dir)}
    path.write_text(yaml.safe_dump(data))
    return path


def write_job(folder: Path, task: int = 1, ready: bool = True, job_yaml: str | None = None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "demo.txt").write_text(f"task {task}\n")
    if job_yaml is not None:
        (folder / "job.yaml").write_text(job_yaml)
    if ready:
        (folder / "READY").write_text("")
    return folder


def subprocess_env(testcell_site: list[Path], **extra: str) -> dict[str, str]:
    env = {
        k: v for k, v in os.environ.items() if not k.startswith(("MLMD_TEST_", "NOTIFY_SOCKET", "WATCHDOG"))
    }
    env["PYTHONPATH"] = os.pathsep.join([*map(str, testcell_site), env.get("PYTHONPATH", "")])
    env["PYTHONUNBUFFERED"] = "1"
    env.update(extra)
    return env


PYTHON = sys.executable
