"""Reading a component's settings mapping with errors that name the file and key."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from mlmd.components import ComponentContext
from mlmd.config import ConfigError


class SettingsReader:
    """Typed access to ``context.settings``; unknown keys are an error at :meth:`done`."""

    def __init__(self, context: ComponentContext, prefix: str) -> None:
        self.settings = dict(context.settings or {})
        self.file = context.cell.source
        self.prefix = prefix
        self.used: set[str] = set()

    def _key(self, key: str) -> str:
        return f"{self.prefix}.{key}"

    def number(self, key: str, default: float, low: float | None = None, high: float | None = None) -> float:
        self.used.add(key)
        value = self.settings.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(self.file, self._key(key), f"expected a number, got {value!r}")
        if (low is not None and value < low) or (high is not None and value > high):
            bounds = _range(low, high)
            raise ConfigError(self.file, self._key(key), f"expected a number {bounds}, got {value}")
        return float(value)

    def integer(self, key: str, default: int, low: int | None = None) -> int:
        value = self.number(key, default, low=low)
        if not float(value).is_integer():
            raise ConfigError(self.file, self._key(key), f"expected an integer, got {value}")
        return int(value)

    def count_or_auto(self, key: str, auto: int) -> int:
        """A count >= 0, or ``auto`` (the default) for the given one."""
        value = self.settings.get(key, "auto")
        if value == "auto":
            self.used.add(key)
            return auto
        return self.integer(key, auto, low=0)

    def text(self, key: str, default: str | None) -> str | None:
        self.used.add(key)
        value = self.settings.get(key, default)
        if value is not None and (not isinstance(value, str) or not value):
            raise ConfigError(self.file, self._key(key), f"expected a non-empty string, got {value!r}")
        return value

    def mapping(self, key: str, default: Mapping[str, str], choices: Sequence[str]) -> Mapping[str, str]:
        self.used.add(key)
        value = self.settings.get(key, default)
        if not isinstance(value, Mapping):
            raise ConfigError(self.file, self._key(key), f"expected a mapping, got {value!r}")
        for k, v in value.items():
            if v not in choices:
                raise ConfigError(
                    self.file, self._key(f"{key}.{k}"), f"expected one of {list(choices)}, got {v!r}"
                )
        return dict(value)

    def done(self) -> None:
        unknown = sorted(set(self.settings) - self.used)
        if unknown:
            raise ConfigError(
                self.file, self._key(unknown[0]), f"unknown setting; expected one of {sorted(self.used)}"
            )


def _range(low: float | None, high: float | None) -> str:
    """How a bounded number is described: ``in [low, high]``, ``>= low`` or ``<= high``."""
    if low is not None and high is not None:
        return f"in [{low}, {high}]"
    return f">= {low}" if low is not None else f"<= {high}"
