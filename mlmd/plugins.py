"""The plugin manager: entry-point plugins, their registrations, selection by cell config.

Built-in plugins are listed in the ``mlmd`` entry-point group of mlmd's own
pyproject.toml, exactly like a third-party package's, so there is one way in.
A hook implementation whose name is not a hook spec fails at start-up
(``check_pending``), so a misspelt hook never goes silently unused.
"""

from __future__ import annotations

import dataclasses
import importlib.metadata
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

import pluggy

from mlmd import hookspecs
from mlmd.components import KINDS, ComponentContext, Factory, TaskTemplate
from mlmd.config import CellConfig, ConfigError

#: stage key in the cell config -> registration hook that fills it.
REGISTRATION_HOOKS: dict[str, str] = {
    "demo_source": "register_demo_sources",
    "scene_source": "register_scene_sources",
    "classifier": "register_classifiers",
    "detector": "register_detectors",
    "predictor": "register_predictors",
    "planner": "register_planners",
    "backend": "register_backends",
}


class PluginError(Exception):
    """A plugin could not be loaded, or registered something invalid."""


@dataclass(frozen=True)
class Registered:
    """A component factory and the plugin that registered it."""

    name: str
    factory: Factory
    plugin: str


@dataclass(frozen=True)
class Command:
    """A command-line command contributed by a plugin."""

    path: tuple[str, ...]
    help: str
    setup: Callable[[Any], None]
    run: Callable[[Any], int]
    plugin: str


class Plugins:
    """A typed facade over pluggy's manager, in the manner of tox 4's."""

    def __init__(
        self,
        modules: Iterable[ModuleType | object] = (),
        entry_points: bool = True,
        disabled: Iterable[str] = (),
    ) -> None:
        self.manager = pluggy.PluginManager(hookspecs.PROJECT)
        self.manager.add_hookspecs(hookspecs)
        for name in disabled:  # as pytest's "-p no:name": the plugin is never loaded
            self.manager.set_blocked(name)
        if entry_points:
            self._load_entry_points()
        for module in modules:
            self.manager.register(module)
        try:
            self.manager.check_pending()
        except pluggy.PluginValidationError as exc:
            raise PluginError(f"a plugin implements a hook that does not exist: {exc}") from None
        self._components: dict[str, dict[str, Registered]] | None = None
        self._templates: dict[int, TaskTemplate] | None = None

    @classmethod
    def for_cell(cls, cell: CellConfig) -> Plugins:
        """The plugins a cell uses: every installed one but those its config disables."""
        return cls(disabled=cell.disable_plugins)

    def _load_entry_points(self) -> None:
        for ep in importlib.metadata.entry_points(group=hookspecs.PROJECT):
            if self.manager.is_blocked(ep.name) or self.manager.get_plugin(ep.name) is not None:
                continue  # the same distribution seen twice on sys.path
            try:
                plugin = ep.load()
            except Exception as exc:
                raise PluginError(f"plugin {ep.name!r} ({ep.value}) failed to import: {exc!r}") from exc
            self.manager.register(plugin, name=ep.name)

    @property
    def hook(self) -> Any:
        return self.manager.hook

    def plugin_names(self) -> list[str]:
        return sorted(name for name, plugin in self.manager.list_name_plugin() if plugin is not None)

    def _plugin_of(self, impl: Any) -> str:
        return self.manager.get_name(impl.plugin) or repr(impl.plugin)

    # ----------------------------------------------------------------- components

    def components(self, kind: str) -> dict[str, Registered]:
        """Every registered component of ``kind`` (a stage key), by name."""
        if self._components is None:
            self._components = {k: self._collect(k) for k in REGISTRATION_HOOKS}
        return self._components[kind]

    def _collect(self, kind: str) -> dict[str, Registered]:
        found: dict[str, Registered] = {}
        caller = getattr(self.manager.hook, REGISTRATION_HOOKS[kind])
        for impl in caller.get_hookimpls():
            plugin = self._plugin_of(impl)

            def register(name: str, factory: Factory, _plugin: str = plugin) -> None:
                if not isinstance(name, str) or not name:
                    raise PluginError(f"plugin {_plugin!r} registered a {kind} with no name")
                if name in found:
                    raise PluginError(
                        f"two plugins register a {kind} named {name!r}: "
                        f"{found[name].plugin!r} and {_plugin!r}"
                    )
                if not callable(factory):
                    raise PluginError(f"plugin {_plugin!r}: {kind} {name!r} factory is not callable")
                found[name] = Registered(name, factory, _plugin)

            impl.function(register=register)
        return found

    def task_templates(self) -> dict[int, TaskTemplate]:
        """Every registered task template, by task number."""
        if self._templates is None:
            templates: dict[int, TaskTemplate] = {}
            owners: dict[int, str] = {}
            for impl in self.manager.hook.register_task_templates.get_hookimpls():
                plugin = self._plugin_of(impl)

                def register(template: TaskTemplate, _plugin: str = plugin) -> None:
                    if not isinstance(template, TaskTemplate):
                        raise PluginError(
                            f"plugin {_plugin!r} registered a task template "
                            f"missing task, video_type, template, fill or goal_reached"
                        )
                    if template.task in templates:
                        raise PluginError(
                            f"two plugins register task {template.task}: "
                            f"{owners[template.task]!r} and {_plugin!r}"
                        )
                    templates[template.task], owners[template.task] = template, _plugin

                impl.function(register=register)
            self._templates = templates
        return self._templates

    def commands(self, errors: list[str] | None = None) -> list[Command]:
        """Every command-line command contributed by a plugin.

        A plugin whose registration raises is left out and its error appended to
        ``errors``, so one broken plugin cannot take the whole command line down.
        """
        found: list[Command] = []
        for impl in self.manager.hook.register_commands.get_hookimpls():
            plugin = self._plugin_of(impl)

            def register(
                path: tuple[str, ...] | str,
                help: str,
                setup: Callable[[Any], None],
                run: Callable[[Any], int],
                _plugin: str = plugin,
            ) -> None:
                words = (path,) if isinstance(path, str) else tuple(path)
                found.append(Command(words, help, setup, run, _plugin))

            try:
                impl.function(register=register)
            except Exception as exc:
                if errors is None:
                    raise
                errors.append(f"plugin {plugin!r} could not register its commands: {exc!r}")
        return found

    # ----------------------------------------------------------------- selection

    def choose(self, cell: CellConfig, kind: str) -> Registered:
        """The component the cell config selects for ``kind``; an unknown name is a
        :class:`ConfigError` that lists the names available."""
        choice = getattr(cell.stages, kind)
        available = self.components(kind)
        if choice.use not in available:
            names = ", ".join(sorted(available)) or "none (no plugin provides one)"
            raise ConfigError(
                cell.source, f"stages.{kind}.use", f"no {kind} named {choice.use!r}; available: {names}"
            )
        return available[choice.use]

    def build(self, cell: CellConfig, kind: str, data_dir: Path) -> Any:
        """Build and configure the component the cell selects for ``kind``."""
        registered = self.choose(cell, kind)
        choice = getattr(cell.stages, kind)
        context = ComponentContext(
            cell=cell, settings=dict(choice.settings), data_dir=data_dir / kind, name=registered.name
        )
        component = registered.factory(context)
        protocol = KINDS[kind]
        if not isinstance(component, protocol):
            raise PluginError(
                f"plugin {registered.plugin!r}: {kind} {registered.name!r} does not implement "
                f"{protocol.__name__}"
            )
        configure = getattr(component, "configure", None)
        if configure is not None:
            configure()
        return component


def describe(plugins: Plugins) -> dict[str, list[str]]:
    """Names of every registered component by kind, for ``mlmd plugins``."""
    out = {kind: sorted(plugins.components(kind)) for kind in REGISTRATION_HOOKS}
    out["task_templates"] = [str(t) for t in sorted(plugins.task_templates())]
    return out


def replace_stage(cell: CellConfig, kind: str, use: str, **settings: Any) -> CellConfig:
    """A copy of ``cell`` with another component serving ``kind`` (for tests and benches)."""
    from mlmd.config import StageChoice

    stages = dataclasses.replace(cell.stages, **{kind: StageChoice(use, settings)})
    return dataclasses.replace(cell, stages=stages)
