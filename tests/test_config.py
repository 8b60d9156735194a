from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from mlmd.config import CellConfig, ConfigError, load_cell_config
from mlmd.model import Category
from tests.support import REPO

CONFIGS = sorted((REPO / "cell_configs").glob("*.yaml"))


def test_there_are_an_embedded_default_and_a_real_cell_template() -> None:
    names = {p.name for p in CONFIGS}
    assert "sim_cell.yaml" in names
    assert "irb120_cell.yaml" in names


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_every_shipped_config_loads(path: Path) -> None:
    cell = load_cell_config(path)
    assert isinstance(cell, CellConfig)
    assert cell.source == path
    assert cell.camera.intrinsics.width > 0
    assert set(cell.classes.values()) <= set(Category)


def test_default_class_table_is_table_one() -> None:
    cell = load_cell_config(REPO / "cell_configs" / "sim_cell.yaml")
    dragged = [c for c, k in cell.classes.items() if k == Category.DRAGGED]
    base = [c for c, k in cell.classes.items() if k == Category.BASE]
    assert len(dragged) == 8 and len(base) == 2


def _broken(tmp_path: Path, edit) -> Path:
    data = yaml.safe_load((REPO / "cell_configs" / "sim_cell.yaml").read_text())
    edit(data)
    path = tmp_path / "cell.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.mark.parametrize(
    ("edit", "key", "expected"),
    [
        (lambda d: d["camera"]["intrinsics"].update(fx=-3), "camera.intrinsics.fx", "> 0"),
        (lambda d: d["camera"]["intrinsics"].update(fx="wide"), "camera.intrinsics.fx", "a number"),
        (lambda d: d["camera"]["pose"].update(xyz=[0.4, 0.0]), "camera.pose.xyz", "3 values"),
        (lambda d: d["camera"].pop("pose"), "camera.pose", "required"),
        (lambda d: d["table"].update(colour="red"), "table.colour", "unknown key"),
        (lambda d: d["workspace"].update(x=[0.6, 0.2]), "workspace.x", "min < max"),
        (lambda d: d["robot"].update(speed_scale=2), "robot.speed_scale", "(0, 1]"),
        (lambda d: d["robot"].update(home_deg=[0, 0, 0]), "robot.home_deg", "6 values"),
        (lambda d: d["robot"].update(home_deg=[0, 0, 0, 0, 170, 0]), "robot.home_deg[4]", "within"),
        (lambda d: d["robot"]["tool"].update(kind="magnet"), "robot.tool.kind", "suction"),
        (lambda d: d["classes"].update(square="heavy"), "classes.square", "dragged"),
        (lambda d: d["stages"]["detector"].pop("use"), "stages.detector.use", "required"),
        (
            lambda d: d["jobs"].update(confirm_before_execute="yes"),
            "jobs.confirm_before_execute",
            "true or false",
        ),
        (lambda d: d["jobs"].update(min_task_confidence=1.5), "jobs.min_task_confidence", "[0, 1]"),
    ],
)
def test_errors_name_the_file_and_key(tmp_path: Path, edit, key: str, expected: str) -> None:
    path = _broken(tmp_path, edit)
    with pytest.raises(ConfigError) as info:
        load_cell_config(path)
    assert info.value.key == key
    assert expected in info.value.message
    assert str(path) in str(info.value)


def test_bad_yaml_names_the_line(tmp_path: Path) -> None:
    path = tmp_path / "cell.yaml"
    path.write_text("name: x\ncamera: [unclosed\n")
    with pytest.raises(ConfigError, match="line"):
        load_cell_config(path)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_cell_config(tmp_path / "nope.yaml")


def test_camera_pose_looks_down_at_the_table() -> None:
    cell = load_cell_config(REPO / "cell_configs" / "sim_cell.yaml")
    rotation = cell.camera.pose.pose().rotation()
    assert rotation[:, 2] == pytest.approx([0, 0, -1], abs=1e-9)  # optical axis straight down
    assert rotation[:, 1] == pytest.approx([-1, 0, 0], abs=1e-9)  # image down = towards the robot
