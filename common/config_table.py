"""One validated TOML table: the reader every config loader (scene, inputs, ...) shares.

Each value is type-checked as it is read (ints widen to floats, booleans never pass as
numbers, NaN/infinity are refused), errors name the file and the full key path, and
``finish()`` rejects any key nobody asked for with a did-you-mean hint — so a typo in a
scene (``fpss``) is an error that says where it is, never a silently ignored setting.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Mapping
from typing import Any

from common.errors import ConfigError


def kind_name(kinds: tuple[type, ...]) -> str:
    names = {int: "an integer", float: "a number", str: "a string", list: "a list",
             bool: "true/false", dict: "a table"}
    return " or ".join(names.get(k, k.__name__) for k in kinds)


class ConfigTable:
    """Reads one table at key path ``where`` of ``file``; see the module docstring."""

    def __init__(self, data: Any, where: str, file: str | None = None) -> None:
        if not isinstance(data, Mapping):
            raise ConfigError(f"must be a table, got {type(data).__name__}", file=file,
                              key=where or None)
        self.data = dict(data)
        self.where = where
        self.file = file
        self.used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.where}.{name}" if self.where else name

    def error(self, name: str, message: str, hint: str | None = None) -> ConfigError:
        return ConfigError(message, file=self.file, key=self.key(name), hint=hint)

    def has(self, name: str) -> bool:
        return name in self.data

    def get(self, name: str, kind: type | tuple[type, ...], default: Any = None, *,
            required: bool = False) -> Any:
        self.used.add(name)
        if name not in self.data:
            if required:
                raise self.error(name, "is required")
            return default
        value = self.data[name]
        kinds = kind if isinstance(kind, tuple) else (kind,)
        if float in kinds and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        if isinstance(value, bool) and bool not in kinds:
            raise self.error(name, f"must be {kind_name(kinds)}, got a boolean")
        if not isinstance(value, kinds):
            raise self.error(name, f"must be {kind_name(kinds)}, got "
                                   f"{type(value).__name__} {value!r}")
        if isinstance(value, float) and not math.isfinite(value):
            raise self.error(name, f"must be a finite number, got {value!r}")
        return value

    def number(self, name: str, default: float, lo: float | None = None,
               hi: float | None = None) -> float:
        v = float(self.get(name, float, default))
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise self.error(name, f"must be within {lo}..{hi}, got {v}")
        return v

    def integer(self, name: str, default: int, lo: int | None = None,
                hi: int | None = None) -> int:
        v = int(self.get(name, int, default))
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise self.error(name, f"must be within {lo}..{hi}, got {v}")
        return v

    def vector(self, name: str, n: int, default: tuple[float, ...], *,
               positive: bool = False) -> tuple[float, ...]:
        value = self.get(name, list, list(default))
        if len(value) != n or not all(isinstance(v, int | float) and not isinstance(v, bool)
                                      and math.isfinite(v) for v in value):
            raise self.error(name, f"must be a list of {n} finite numbers, got {value!r}")
        if positive and any(v <= 0 for v in value):
            raise self.error(name, f"must be positive, got {value!r}")
        return tuple(float(v) for v in value)

    def table(self, name: str) -> ConfigTable:
        self.used.add(name)
        return ConfigTable(self.data.get(name, {}), self.key(name), self.file)

    def finish(self) -> None:
        for k in self.data:
            if k not in self.used:
                close = difflib.get_close_matches(k, sorted(self.used), n=1)
                hint = f"did you mean '{close[0]}'?" if close else \
                    f"known keys here: {', '.join(sorted(self.used)) or '(none)'}"
                raise self.error(k, "unknown key", hint=hint)
