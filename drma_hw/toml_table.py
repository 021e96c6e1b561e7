"""Validated reading of TOML files: every value checked for type and range, every error one
line naming the file and the dotted key (the robot description, the joint reference marks)."""

from __future__ import annotations

import math
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

ErrorFactory = Callable[[Path, str, str], Exception]  # (file, dotted key, problem) -> the exception to raise


def read_toml(path: Path, error: ErrorFactory) -> dict[str, Any]:
    """The parsed document at ``path``; a missing, unreadable or malformed file is ``error``."""
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise error(path, "", "file not found") from None
    except OSError as exc:
        raise error(path, "", f"cannot read file: {exc.strerror}") from None
    except UnicodeDecodeError:
        raise error(path, "", "not a UTF-8 text file") from None
    except tomllib.TOMLDecodeError as exc:
        raise error(path, "", f"not valid TOML: {exc}") from None


class TomlTable:
    """A TOML table with its dotted key path, so every error names file and key.

    ``error(path, key, problem)`` builds the exception a bad value raises (the description's
    :class:`~drma_hw.errors.DescriptionError`, a calibration file's CalibrationError, ...).
    :meth:`done` refuses keys nobody read, so a misspelt key is never silently ignored."""

    def __init__(self, path: Path, key: str, data: Any, error: ErrorFactory) -> None:
        self.path, self.key, self._error = path, key, error
        if not isinstance(data, dict):
            raise error(path, key or "<top>", f"expected a table, got {_describe(data)}")
        self.data: dict[str, Any] = data
        self.used: set[str] = set()

    def _k(self, name: str) -> str:
        return f"{self.key}.{name}" if self.key else name

    def error(self, name: str, problem: str) -> Exception:
        return self._error(self.path, self._k(name), problem)

    def raw(self, name: str) -> Any:
        self.used.add(name)
        if name not in self.data:
            raise self.error(name, "missing key")
        return self.data[name]

    def has(self, name: str) -> bool:
        return name in self.data

    def table(self, name: str) -> "TomlTable":
        return TomlTable(self.path, self._k(name), self.raw(name), self._error)

    def number(self, name: str, *, positive: bool = False, nonnegative: bool = False) -> float:
        value = self.raw(name)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(name, f"expected a number, got {_describe(value)}")
        value = float(value)
        if not math.isfinite(value):
            raise self.error(name, f"expected a finite number, got {value}")
        if positive and value <= 0.0:
            raise self.error(name, f"must be > 0, got {value}")
        if nonnegative and value < 0.0:
            raise self.error(name, f"must be >= 0, got {value}")
        return value

    def integer(self, name: str, lo: int | None = None, hi: int | None = None) -> int:
        value = self.raw(name)
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(name, f"expected an integer, got {_describe(value)}")
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise self.error(name, f"must be in [{lo}, {hi}], got {value}")
        return value

    def string(self, name: str) -> str:
        value = self.raw(name)
        if not isinstance(value, str) or not value:
            raise self.error(name, f"expected a non-empty string, got {_describe(value)}")
        return value

    def vector(self, name: str, n: int | None = None, *, positive: bool = False) -> tuple[float, ...]:
        value = self.raw(name)
        if not isinstance(value, list):
            raise self.error(name, f"expected a list of numbers, got {_describe(value)}")
        if n is not None and len(value) != n:
            raise self.error(name, f"expected {n} numbers, got {len(value)}")
        out = []
        for i, v in enumerate(value):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise self.error(f"{name}[{i}]", f"expected a number, got {_describe(v)}")
            if not math.isfinite(float(v)):
                raise self.error(f"{name}[{i}]", f"expected a finite number, got {v}")
            if positive and v <= 0:
                raise self.error(f"{name}[{i}]", f"must be > 0, got {v}")
            out.append(float(v))
        return tuple(out)

    def vector3(self, name: str, *, positive: bool = False) -> tuple[float, float, float]:
        """Three numbers (a point, a size, angles)."""
        v = self.vector(name, 3, positive=positive)
        return v[0], v[1], v[2]

    def tables(self, name: str) -> list["TomlTable"]:
        value = self.raw(name)
        if not isinstance(value, list) or not value:
            raise self.error(name, f"expected a non-empty list of tables, got {_describe(value)}")
        return [TomlTable(self.path, f"{self._k(name)}[{i}]", v, self._error) for i, v in enumerate(value)]

    def done(self) -> None:
        """Reject keys nobody read: a misspelt key must not be silently ignored."""
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise self.error(unknown[0], f"unknown key (known here: {', '.join(sorted(self.used))})")


def _describe(value: Any) -> str:
    text = repr(value)
    if len(text) > 40:
        text = text[:37] + "..."
    return f"{type(value).__name__} {text}"
