from __future__ import annotations

import types
from pathlib import Path

import pytest

from mlmd import hookimpl
from mlmd.config import ConfigError, load_cell_config
from mlmd.plugins import REGISTRATION_HOOKS, PluginError, Plugins
from tests.support import REPO, write_test_config


def _module(name: str = "a_plugin", **functions) -> types.ModuleType:
    module = types.ModuleType(name)
    for name, fn in functions.items():
        setattr(module, name, hookimpl(fn))
    return module


def test_builtin_plugins_come_through_the_entry_point_group() -> None:
    names = Plugins().plugin_names()
    assert "job_files" in names  # registered in pyproject.toml's [project.entry-points.mlmd]
    assert "job_folder" in Plugins().components("demo_source")


def test_a_misspelt_hook_fails_at_start_up() -> None:
    def register_detector(register):
        register("x", lambda ctx: None)

    with pytest.raises(PluginError, match="register_detector"):
        Plugins([_module(register_detector=register_detector)], entry_points=False)


def test_every_hook_spec_is_documented() -> None:
    from mlmd import hookspecs

    for name in [
        *REGISTRATION_HOOKS.values(),
        "register_task_templates",
        "register_commands",
        "before_state",
        "after_state",
        "state_error",
    ]:
        doc = getattr(hookspecs, name).__doc__
        assert doc and len(doc.split()) > 8, name


def test_two_components_with_one_name_are_refused() -> None:
    def register_detectors(register):
        register("same", lambda ctx: None)

    a = _module("one", register_detectors=register_detectors)
    b = _module("two", register_detectors=register_detectors)
    plugins = Plugins([a, b], entry_points=False)
    with pytest.raises(PluginError, match="two plugins register a detector named 'same'"):
        plugins.components("detector")


def test_unknown_component_name_lists_those_available(with_testcell: None, tmp_path: Path) -> None:
    config = write_test_config(tmp_path / "cell.yaml")
    text = config.read_text().replace("use: test_one", "use: yolo")
    config.write_text(text)
    cell = load_cell_config(config)
    with pytest.raises(ConfigError) as info:
        Plugins().choose(cell, "detector")
    assert info.value.key == "stages.detector.use"
    assert "'yolo'" in info.value.message and "test_one" in info.value.message


def test_a_component_not_implementing_its_protocol_is_refused(tmp_path: Path) -> None:
    def register_detectors(register):
        register("lazy", lambda ctx: object())

    plugins = Plugins([_module(register_detectors=register_detectors)], entry_points=True)
    cell = load_cell_config(REPO / "cell_configs" / "sim_cell.yaml")
    from mlmd.plugins import replace_stage

    with pytest.raises(PluginError, match="does not implement Detector"):
        plugins.build(replace_stage(cell, "detector", "lazy"), "detector", tmp_path)


def test_third_party_plugin_installed_through_an_entry_point(with_testcell: None) -> None:
    plugins = Plugins(disabled=["tasks"])
    assert "testcell" in plugins.plugin_names()
    assert "tasks" not in plugins.plugin_names()
    assert "test_one" in plugins.components("detector")
    assert plugins.components("detector")["test_one"].plugin == "testcell"
    assert sorted(plugins.task_templates()) == [1, 2, 3, 4, 5, 6]


def test_a_cell_can_disable_an_installed_plugin(with_testcell: None, tmp_path: Path) -> None:
    cell = load_cell_config(write_test_config(tmp_path / "cell.yaml"))
    assert cell.disable_plugins == ("tasks",)
    assert "tasks" not in Plugins.for_cell(cell).plugin_names()
    both = Plugins()
    with pytest.raises(PluginError, match="two plugins register task 1"):
        both.task_templates()


def test_a_plugin_that_fails_to_import_is_named(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from tests.support import install_entry_point

    install_entry_point(tmp_path, "broken", {"broken": "no_such_module_here"})
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(PluginError, match=r"'broken'.*failed to import"):
        Plugins()
