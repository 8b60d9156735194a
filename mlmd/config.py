"""Cell configs: one YAML file describes one cell, loaded into typed, validated objects.

Every error names the file, the key path and what was expected, for example::

    cell_configs/sim.yaml: camera.intrinsics.fx: expected a number > 0, got -3

The loader is generic over frozen dataclasses: a field's type says what the YAML must
hold, a field's default makes it optional, and ``__post_init__`` checks ranges by raising
:class:`Invalid` for one of its own keys.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from mlmd.model import CameraIntrinsics, Category, Pose


class ConfigError(Exception):
    """A config error that names the file, the key path and what was expected."""

    def __init__(self, file: Path | str | None, key: str, message: str) -> None:
        self.file, self.key, self.message = file, key, message
        where = f"{file}: " if file else ""
        super().__init__(f"{where}{key or '(top level)'}: {message}")


class Invalid(Exception):
    """Raised by a config dataclass's ``__post_init__``: ``key`` is relative to it."""

    def __init__(self, key: str, message: str) -> None:
        self.key, self.message = key, message
        super().__init__(f"{key}: {message}")


# --------------------------------------------------------------------------- sections


@dataclass(frozen=True)
class PoseConfig:
    """A pose as the YAML writes it: ``xyz`` in metres, ``rpy_deg`` fixed-axis degrees."""

    xyz: tuple[float, float, float]
    rpy_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def pose(self) -> Pose:
        return Pose.from_xyz_rpy(self.xyz, tuple(math.radians(a) for a in self.rpy_deg))  # type: ignore[arg-type]


@dataclass(frozen=True)
class IntrinsicsConfig:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: tuple[float, ...] = ()
    reprojection_error_px: float | None = None

    def __post_init__(self) -> None:
        for key in ("width", "height", "fx", "fy"):
            if getattr(self, key) <= 0:
                raise Invalid(key, f"expected a number > 0, got {getattr(self, key)}")

    def intrinsics(self) -> CameraIntrinsics:
        return CameraIntrinsics(
            self.width, self.height, self.fx, self.fy, self.cx, self.cy, tuple(self.distortion)
        )


@dataclass(frozen=True)
class CameraConfig:
    """The cell camera: its intrinsics and its pose in the robot base frame (X_BC)."""

    intrinsics: IntrinsicsConfig
    pose: PoseConfig
    depth_unit_m: float = 0.001
    pose_reprojection_error_px: float | None = None


@dataclass(frozen=True)
class TableConfig:
    """The table top: its height in the base frame and its extent (centre, size) in metres."""

    height: float
    centre: tuple[float, float]
    size: tuple[float, float]


@dataclass(frozen=True)
class WorkspaceConfig:
    """The box the tool centre point must stay in, in the base frame, metres."""

    x: tuple[float, float]
    y: tuple[float, float]
    z: tuple[float, float]

    def __post_init__(self) -> None:
        for key in ("x", "y", "z"):
            lo, hi = getattr(self, key)
            if lo >= hi:
                raise Invalid(key, f"expected [min, max] with min < max, got [{lo}, {hi}]")

    def contains(self, point: tuple[float, float, float] | Any, margin: float = 0.0) -> bool:
        return not self.outside(np.asarray(point, dtype=float).reshape(1, 3), margin).size

    def outside(self, points: Any, margin: float = 0.0) -> np.ndarray:
        """Indices of the (N, 3) ``points`` outside the box grown by ``margin``, in order."""
        lo = np.array([self.x[0], self.y[0], self.z[0]]) - margin
        hi = np.array([self.x[1], self.y[1], self.z[1]]) + margin
        points = np.asarray(points, dtype=float)
        return np.flatnonzero(np.any((points < lo) | (points > hi), axis=1))


@dataclass(frozen=True)
class ToolConfig:
    """The tool on tool0: ``kind`` suction or gripper, its TCP offset from tool0 (m)."""

    kind: str = "suction"
    tcp_offset: tuple[float, float, float] = (0.0, 0.0, 0.1)

    def __post_init__(self) -> None:
        if self.kind not in ("suction", "gripper"):
            raise Invalid("kind", f"expected 'suction' or 'gripper', got {self.kind!r}")


IRB120_LIMITS_DEG = ((-165, 165), (-110, 110), (-110, 70), (-160, 160), (-120, 120), (-400, 400))
IRB120_SPEEDS_DEG_S = (250, 250, 250, 320, 320, 420)


@dataclass(frozen=True)
class RobotConfig:
    """The arm: joint limits, axis speeds (ABB's figures by default) and a speed scale."""

    model: str = "irb120"
    joint_limits_deg: tuple[tuple[float, float], ...] = IRB120_LIMITS_DEG
    max_speed_deg_s: tuple[float, ...] = IRB120_SPEEDS_DEG_S
    speed_scale: float = 0.5
    home_deg: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 90.0, 0.0)
    tool: ToolConfig = field(default_factory=ToolConfig)

    def __post_init__(self) -> None:
        if not 0 < self.speed_scale <= 1:
            raise Invalid("speed_scale", f"expected a number in (0, 1], got {self.speed_scale}")
        n = len(self.joint_limits_deg)
        for key in ("max_speed_deg_s", "home_deg"):
            if len(getattr(self, key)) != n:
                raise Invalid(key, f"expected {n} values (one per joint), got {len(getattr(self, key))}")
        for i, (lo, hi) in enumerate(self.joint_limits_deg):
            if lo >= hi:
                raise Invalid(
                    f"joint_limits_deg[{i}]", f"expected [min, max] with min < max, got [{lo}, {hi}]"
                )
            if not lo <= self.home_deg[i] <= hi:
                raise Invalid(f"home_deg[{i}]", f"expected within [{lo}, {hi}], got {self.home_deg[i]}")


@dataclass(frozen=True)
class StageChoice:
    """Which registered component serves a stage (``use``) and its own ``settings``."""

    use: str
    settings: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class StagesConfig:
    demo_source: StageChoice
    scene_source: StageChoice
    classifier: StageChoice
    detector: StageChoice
    predictor: StageChoice
    planner: StageChoice
    backend: StageChoice


@dataclass(frozen=True)
class JobsConfig:
    """How jobs run: operator holds, the classifier's threshold, inbox settling, and
    whether DETECT's work that needs no task label starts beside CLASSIFY."""

    confirm_before_execute: bool = False
    min_task_confidence: float = 0.6
    inbox_settle_s: float = 2.0
    #: capture and detect the scene, and find and detect the demo's START and END frames,
    #: while the classifier runs (False: all of it in DETECT, after the label)
    detect_beside_classify: bool = True

    def __post_init__(self) -> None:
        if not 0 <= self.min_task_confidence <= 1:
            raise Invalid(
                "min_task_confidence", f"expected a number in [0, 1], got {self.min_task_confidence}"
            )
        if self.inbox_settle_s < 0:
            raise Invalid("inbox_settle_s", f"expected a number >= 0, got {self.inbox_settle_s}")


@dataclass(frozen=True)
class DaemonConfig:
    """Where the daemon keeps its files; relative paths are under the state directory.

    ``state_dir`` defaults to ``$STATE_DIRECTORY`` (set by systemd's StateDirectory=)
    and otherwise to ``~/.local/state/mlmd``.
    """

    state_dir: Path | None = None
    inbox: Path = Path("inbox")
    control_socket: Path = Path("control.sock")
    watchdog_s: float | None = None


DEFAULT_CLASSES: Mapping[str, Category] = {
    "square": Category.DRAGGED,
    "round": Category.DRAGGED,
    "flower": Category.DRAGGED,
    "pentagon": Category.DRAGGED,
    "hexagon": Category.DRAGGED,
    "letter_g": Category.DRAGGED,
    "letter_e": Category.DRAGGED,
    "letter_a": Category.DRAGGED,
    "white_container": Category.BASE,
    "black_container": Category.BASE,
}


@dataclass(frozen=True)
class CellConfig:
    """One cell: camera, table, workspace, robot, class table, stage choices, jobs."""

    name: str
    camera: CameraConfig
    table: TableConfig
    workspace: WorkspaceConfig
    stages: StagesConfig
    robot: RobotConfig = field(default_factory=RobotConfig)
    classes: Mapping[str, Category] = field(default_factory=lambda: dict(DEFAULT_CLASSES))
    jobs: JobsConfig = field(default_factory=JobsConfig)
    daemon: DaemonConfig = field(default_factory=DaemonConfig)
    #: installed plugins this cell must not load, by entry-point name
    disable_plugins: tuple[str, ...] = ()
    source: Path | None = None  # the file it was loaded from; not read from YAML

    def __post_init__(self) -> None:
        if not self.classes:
            raise Invalid("classes", "expected at least one class: category entry")

    def class_names(self) -> tuple[str, ...]:
        return tuple(self.classes)


# --------------------------------------------------------------------------- loading


def shipped_config(name: str = "sim_cell.yaml") -> Path:
    """A cell config shipped with mlmd; the default is the embedded simulated cell."""
    from importlib.resources import files

    return Path(str(files("mlmd_cell_configs") / name))


def load_cell_config(path: Path | str) -> CellConfig:
    """Read and validate a cell config file; raise :class:`ConfigError` naming the key."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(path, "", f"cannot read the file: {exc.strerror}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ConfigError(path, "", f"not valid YAML{where}: {getattr(exc, 'problem', exc)}") from None
    config = parse(CellConfig, data, file=path)
    return dataclasses.replace(config, source=path)


def parse(cls: type, data: Any, file: Path | str | None = None, key: str = "") -> Any:
    """Build dataclass ``cls`` from plain YAML data, checking every type on the way."""
    try:
        return _build(cls, data, key)
    except Invalid as exc:
        raise ConfigError(file, exc.key, exc.message) from None


def _join(key: str, sub: str) -> str:
    if not key:
        return sub
    return f"{key}{sub}" if sub.startswith("[") else f"{key}.{sub}"


def _describe(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _build(tp: Any, value: Any, key: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any or tp is object:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        errors = []
        for option in options:
            try:
                return _build(option, value, key)
            except Invalid as exc:
                errors.append(exc.message)
        raise Invalid(key, " or ".join(errors))
    if dataclasses.is_dataclass(tp):
        return _build_dataclass(tp, value, key)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        choices = [m.value for m in tp]
        if value not in choices:
            raise Invalid(key, f"expected one of {choices}, got {_describe(value)}")
        return tp(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise Invalid(key, f"expected true or false, got {_describe(value)}")
        return value
    if tp in (int, float):
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or (tp is int and not float(value).is_integer())
        ):
            raise Invalid(
                key, f"expected {'an integer' if tp is int else 'a number'}, got {_describe(value)}"
            )
        if isinstance(value, float) and not math.isfinite(value):
            raise Invalid(key, f"expected a finite number, got {value}")
        return tp(value)
    if tp is str:
        if not isinstance(value, str) or not value:
            raise Invalid(key, f"expected a non-empty string, got {_describe(value)}")
        return value
    if tp is Path:
        if not isinstance(value, str) or not value:
            raise Invalid(key, f"expected a path, got {_describe(value)}")
        return Path(value)
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise Invalid(key, f"expected a list, got {_describe(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_build(args[0], v, _join(key, f"[{i}]")) for i, v in enumerate(value))
        if len(value) != len(args):
            raise Invalid(key, f"expected a list of {len(args)} values, got {len(value)}")
        return tuple(
            _build(a, v, _join(key, f"[{i}]")) for i, (a, v) in enumerate(zip(args, value, strict=True))
        )
    if origin in (dict, Mapping, typing.Mapping) or tp in (dict, Mapping):
        if not isinstance(value, dict):
            raise Invalid(key, f"expected a mapping, got {_describe(value)}")
        kt, vt = args or (str, Any)
        return {_build(kt, k, key): _build(vt, v, _join(key, str(k))) for k, v in value.items()}
    raise TypeError(f"config loader cannot build {tp!r} at {key}")


def _build_dataclass(cls: Any, value: Any, key: str) -> Any:
    if not isinstance(value, dict):
        raise Invalid(key, f"expected a mapping with keys {_field_names(cls)}, got {_describe(value)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name != "source"}
    unknown = [k for k in value if k not in fields]
    if unknown:
        raise Invalid(_join(key, str(unknown[0])), f"unknown key; expected one of {_field_names(cls)}")
    kwargs = {}
    for name, f in fields.items():
        if name in value:
            kwargs[name] = _build(hints[name], value[name], _join(key, name))
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise Invalid(_join(key, name), "missing; this key is required")
    try:
        return cls(**kwargs)
    except Invalid as exc:
        raise Invalid(_join(key, exc.key), exc.message) from None


def _field_names(cls: Any) -> list[str]:
    return [f.name for f in dataclasses.fields(cls) if f.name != "source"]
