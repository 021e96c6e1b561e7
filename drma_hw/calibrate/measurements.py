"""Kinematic calibration measurements: joint readings paired with measured tool positions.

CSV format (one measurement per row, ``#`` starts a comment line, columns in any order)::

    side,torso,left_1,...,left_7,right_1,...,right_7,x,y,z
    left,0.0012,1.8301,...,0.4501,-0.201,0.9012

- ``side``: which suction-cup tip was measured (``left`` or ``right``);
- one column per joint: the joint angle (rad) the robot reported, read through the
  calibration file the fit starts from (``--robot``);
- ``x, y, z``: the measured tip position (m), in the world frame, or in the measuring
  device's own frame when the fit estimates that frame (``--fit-frame``).
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..description import SIDES, RobotDescription
from .errors import MeasurementFileError

POSITION_COLUMNS = ("x", "y", "z")


@dataclass(frozen=True)
class MeasurementSet:
    """N measurements: which tool, the joint readings (N×nq, rad), the tip positions (N×3, m)."""

    sides: tuple[str, ...]
    q: np.ndarray
    p: np.ndarray
    source: str = "<memory>"
    lines: tuple[int, ...] = ()  # line number of each sample in the source file (empty: none)

    def __post_init__(self) -> None:
        n = len(self.sides)
        if self.q.ndim != 2 or self.q.shape[0] != n or self.p.shape != (n, 3):
            raise ValueError(f"inconsistent shapes: {n} sides, q {self.q.shape}, p {self.p.shape}")
        if self.lines and len(self.lines) != n:
            raise ValueError(f"{len(self.lines)} line numbers for {n} samples")

    def where(self, i: int) -> str:
        """Where sample ``i`` came from, for messages: ``file.csv:12`` or ``sample 12``."""
        return f"{self.source}:{self.lines[i]}" if self.lines else f"sample {i}"

    def __len__(self) -> int:
        return len(self.sides)

    @property
    def measured_sides(self) -> tuple[str, ...]:
        """The sides that have at least one measurement, in SIDES order."""
        return tuple(s for s in SIDES if s in self.sides)

    def mask(self, side: str) -> np.ndarray:
        return np.array([s == side for s in self.sides], dtype=bool)


def columns(desc: RobotDescription) -> list[str]:
    """The CSV header for ``desc``."""
    return ["side", *desc.joint_names, *POSITION_COLUMNS]


def write_csv(path: str | Path, desc: RobotDescription, data: MeasurementSet, comment: str = "") -> None:
    """Write measurements in the format :func:`read_csv` reads (full float precision)."""
    buf = io.StringIO()
    for line in comment.splitlines():
        buf.write(f"# {line}\n")
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns(desc))
    for side, q, p in zip(data.sides, data.q, data.p):
        w.writerow([side, *(repr(float(v)) for v in q), *(repr(float(v)) for v in p)])
    Path(path).write_text(buf.getvalue(), encoding="utf-8")


def read_csv(path: str | Path, desc: RobotDescription) -> MeasurementSet:
    """Read and check a measurement CSV.

    Raises:
        MeasurementFileError: naming the file, the line and the column for a missing or
            unknown column, an unknown side, a value that is not a finite number, or no rows.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise MeasurementFileError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise MeasurementFileError(f"{path}: cannot read: {exc}") from None
    lines = [(i + 1, line) for i, line in enumerate(text.splitlines()) if line.strip() and not line.lstrip().startswith("#")]
    if not lines:
        raise MeasurementFileError(f"{path}: no header and no measurements")
    header_line, header_text = lines[0]
    header = [h.strip() for h in next(csv.reader([header_text]))]
    expected = columns(desc)
    missing = [c for c in expected if c not in header]
    unknown = [c for c in header if c not in expected]
    dupes = sorted({c for c in header if header.count(c) > 1})
    if missing or unknown or dupes:
        parts = []
        if missing:
            parts.append(f"missing column(s) {', '.join(missing)}")
        if unknown:
            parts.append(f"unknown column(s) {', '.join(unknown)}")
        if dupes:
            parts.append(f"repeated column(s) {', '.join(dupes)}")
        raise MeasurementFileError(f"{path}:{header_line}: header: {'; '.join(parts)} (expected: {','.join(expected)})")
    col = {name: header.index(name) for name in expected}
    sides: list[str] = []
    qs: list[list[float]] = []
    ps: list[list[float]] = []
    linenos: list[int] = []
    for lineno, row_text in lines[1:]:
        row = [c.strip() for c in next(csv.reader([row_text]))]
        if len(row) != len(header):
            raise MeasurementFileError(f"{path}:{lineno}: {len(row)} fields, header has {len(header)}")
        side = row[col["side"]]
        if side not in SIDES:
            raise MeasurementFileError(f"{path}:{lineno}: column side: {side!r} is not one of {', '.join(SIDES)}")

        def number(name: str, row: list[str] = row, lineno: int = lineno) -> float:  # bound to this line
            cell = row[col[name]]
            try:
                value = float(cell)
            except ValueError:
                raise MeasurementFileError(f"{path}:{lineno}: column {name}: {cell!r} is not a number") from None
            if not math.isfinite(value):
                raise MeasurementFileError(f"{path}:{lineno}: column {name}: {cell!r} is not a finite number")
            return value

        sides.append(side)
        linenos.append(lineno)
        qs.append([number(j) for j in desc.joint_names])
        ps.append([number(c) for c in POSITION_COLUMNS])
    if not sides:
        raise MeasurementFileError(f"{path}: header but no measurements")
    return MeasurementSet(tuple(sides), np.array(qs), np.array(ps), source=str(path), lines=tuple(linenos))
