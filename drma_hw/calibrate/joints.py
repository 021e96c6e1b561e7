"""Joint calibration: encoder zero offsets and direction signs from readings at marked poses.

For each joint the operator holds the joint at reference marks of known angle q_m (drives
disabled, or in a safe low-gain mode, so a person can move it) and the tool reads the raw
encoder position c_m. The file's model of a joint is

    c = zero_offset + sign · k · q,      k = gear_ratio · counts_per_rev / 2π  (counts/rad)

A line fitted through the (q_m, c_m) gives the sign (slope's sign) and checks |slope| against
k (a wrong gear ratio or a joint that was not at its mark shows up here); with k known, the
zero offset is the mean of c_m − sign·k·q_m, rounded to a count. Then the joint is pushed
against both hard stops: the soft limits must lie inside that travel (by ``stop_margin``)
and the home pose inside the limits, or the result is refused.

The hardware is reached through two small interfaces, so the same workflow runs against the
real drives, emulated drives on a virtual bus, or a test double:

- :class:`CountsReader` reads one joint's raw encoder position (CiA 402 0x6064), never moves;
- :class:`Operator` blocks until the joint is at the requested target (a person at the
  robot, prompted by the CLI; a script in tests). Library code never prompts.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Protocol

import numpy as np

from ..description import RobotDescription, shipped_calibration
from ..toml_table import TomlTable, read_toml
from .errors import CalibrationError, UnsafeCalibrationError
from .writer import CalibrationUpdate

log = logging.getLogger(__name__)

DEFAULT_REFERENCES = shipped_calibration("joint_references.toml")
SLOPE_TOLERANCE = 0.02  # |measured counts/rad| may differ from the file's k by 2 %
MIN_MARK_SPREAD = 0.2  # rad between the outermost marks of a joint


class CountsReader(Protocol):
    """Raw encoder positions of the drives; reading never moves a joint."""

    def read_counts(self, joint: str) -> int:
        """Raw position actual value (counts, the drive's own zero) of ``joint``'s drive."""
        ...


TargetKind = Literal["mark", "lower_stop", "upper_stop"]


@dataclass(frozen=True)
class Target:
    """Where the operator is asked to hold a joint."""

    joint: str
    kind: TargetKind
    q: float | None  # the mark's angle (rad); None for a hard stop
    index: int  # 1-based position in the joint's sequence
    total: int

    def describe(self) -> str:
        if self.kind == "mark":
            return f"{self.joint}: hold at the mark q = {self.q:+.4f} rad ({math.degrees(self.q):+.1f}°) [{self.index}/{self.total}]"  # type: ignore[arg-type]  # a mark has q
        end = "lower (negative)" if self.kind == "lower_stop" else "upper (positive)"
        return f"{self.joint}: push gently against the {end} hard stop [{self.index}/{self.total}]"


class Operator(Protocol):
    def place(self, target: Target) -> None:
        """Return once the joint is held at ``target``; raise KeyboardInterrupt to abort."""
        ...


@dataclass(frozen=True)
class References:
    """The marks and tolerances of ``calibration/joint_references.toml``."""

    path: Path
    marks: dict[str, tuple[float, ...]]
    reads: int = 20
    still_counts: int = 200
    mark_tolerance: float = 0.01  # rad
    stop_margin: float = 0.02  # rad
    record_stops: bool = True


def load_references(desc: RobotDescription, path: str | Path | None = None) -> References:
    """Load and check the reference marks against the robot.

    Raises:
        CalibrationError: naming the file and key for a missing or unknown joint, fewer than
            two marks, marks closer than 0.2 rad, or a mark outside the joint's limits.
    """
    path = Path(path) if path is not None else DEFAULT_REFERENCES
    top = TomlTable(path, "", read_toml(path, _error), _error)
    if top.integer("schema") != 1:
        raise top.error("schema", f"expected 1, got {top.raw('schema')!r}")
    marks_t = top.table("marks")
    extra = sorted(set(marks_t.data) - set(desc.joint_names))
    if extra:
        raise marks_t.error(extra[0], f"no such joint (joints: {', '.join(desc.joint_names)})")
    marks: dict[str, tuple[float, ...]] = {}
    for jspec in desc.joints:
        if not marks_t.has(jspec.name):
            raise marks_t.error(jspec.name, "missing (every joint needs at least two marks)")
        value = marks_t.vector(jspec.name)
        if len(value) < 2 or max(value) - min(value) < MIN_MARK_SPREAD:
            raise marks_t.error(jspec.name, f"needs at least two marks at least {MIN_MARK_SPREAD} rad apart to fit a sign and an offset")
        for v in value:
            if not jspec.lower <= v <= jspec.upper:
                raise marks_t.error(jspec.name, f"mark {v} rad is outside the joint limits [{jspec.lower}, {jspec.upper}]")
        marks[jspec.name] = value
    marks_t.done()

    def number(name: str, default: float, positive: bool = True) -> float:
        return top.number(name, positive=positive, nonnegative=not positive) if top.has(name) else default

    def integer(name: str, default: int) -> int:
        return top.integer(name, 1) if top.has(name) else default

    record_stops = top.raw("record_stops") if top.has("record_stops") else True
    if not isinstance(record_stops, bool):
        raise top.error("record_stops", "expected true or false")
    refs = References(
        path=path,
        marks=marks,
        reads=integer("reads", 20),
        still_counts=integer("still_counts", 200),
        mark_tolerance=number("mark_tolerance", 0.01),
        stop_margin=number("stop_margin", 0.02, positive=False),
        record_stops=record_stops,
    )
    top.done()
    return refs


def _error(path: Path, key: str, problem: str) -> CalibrationError:
    return CalibrationError(f"{path}: {key}: {problem}" if key else f"{path}: {problem}")


@dataclass(frozen=True)
class Reading:
    target: Target
    counts: float  # mean of the reads
    spread: int  # max − min of the reads


@dataclass(frozen=True)
class JointFit:
    """The fitted encoder mapping of one joint and the checks it passed."""

    joint: str
    sign: int
    zero_offset: int
    old_sign: int
    old_zero_offset: int
    counts_per_rad: float  # from the file
    measured_counts_per_rad: float  # |slope| of the line through the marks
    mark_residuals: tuple[float, ...]  # rad, per mark, with the fitted mapping
    stops: tuple[float, float] | None  # hard stops in q (fitted mapping), if recorded

    @property
    def changed(self) -> bool:
        return self.sign != self.old_sign or self.zero_offset != self.old_zero_offset

    @property
    def offset_change(self) -> float:
        """True angle − what the old file read (rad), for an unchanged sign; the same
        convention as the kinematic calibration's offsets."""
        return -(self.zero_offset - self.old_zero_offset) * self.sign / self.counts_per_rad


@dataclass(frozen=True)
class JointCalibration:
    description: RobotDescription
    fits: dict[str, JointFit]
    readings: tuple[Reading, ...] = field(repr=False)
    warnings: tuple[str, ...] = ()

    def update(self, note: str = "") -> CalibrationUpdate:
        return CalibrationUpdate(
            zero_offsets={j: f.zero_offset for j, f in self.fits.items() if f.zero_offset != f.old_zero_offset},
            signs={j: f.sign for j, f in self.fits.items() if f.sign != f.old_sign},
            note=note,
        )


def targets_for(joint: str, references: References) -> list[Target]:
    """The operator's sequence for one joint: every mark, then both hard stops."""
    kinds: list[tuple[TargetKind, float | None]] = [("mark", q) for q in references.marks[joint]]
    if references.record_stops:
        kinds += [("lower_stop", None), ("upper_stop", None)]
    return [Target(joint, kind, q, i + 1, len(kinds)) for i, (kind, q) in enumerate(kinds)]


def record(reader: CountsReader, target: Target, reads: int, still_counts: int) -> Reading:
    """Average ``reads`` raw readings of the target's joint; refuse a joint that moved."""
    values = [int(reader.read_counts(target.joint)) for _ in range(reads)]
    spread = max(values) - min(values)
    if spread > still_counts:
        raise CalibrationError(
            f"{target.joint} moved while recording ({spread} counts spread over {reads} reads, "
            f"allowed {still_counts}): hold it still at the target and record again"
        )
    return Reading(target, float(np.mean(values)), spread)


def fit_joint(desc: RobotDescription, joint: str, readings: list[Reading], references: References) -> JointFit:
    """Fit sign and zero offset of one joint from its readings and check the result.

    Raises:
        CalibrationError: the measured counts/rad differ from the file by more than 2 %, or a
            mark does not fit (the joint was not at it).
        UnsafeCalibrationError: a soft limit lies beyond a recorded hard stop (less than
            ``stop_margin`` inside it), or the home pose lies outside the recorded travel.
    """
    spec = desc.joint(joint)
    can = spec.can
    k = can.counts_per_rad
    marks = [r for r in readings if r.target.kind == "mark"]
    q = np.array([r.target.q for r in marks], dtype=float)
    c = np.array([r.counts for r in marks])
    slope, _ = np.polyfit(q, c, 1)
    if abs(abs(slope) / k - 1.0) > SLOPE_TOLERANCE:
        raise CalibrationError(
            f"{joint}: the marks give {abs(slope):.0f} counts/rad, the file {k:.0f} (gear_ratio {can.gear_ratio} × "
            f"counts_per_rev {can.counts_per_rev} / 2π): a wrong gear ratio in the file, or the joint was not at its marks"
        )
    sign = 1 if slope > 0 else -1
    zero = int(round(float(np.mean(c - sign * k * q))))
    residuals = (c - (zero + sign * k * q)) / k * sign
    worst = int(np.argmax(np.abs(residuals)))
    if abs(residuals[worst]) > references.mark_tolerance:
        raise CalibrationError(
            f"{joint}: the reading at mark q = {q[worst]:+.4f} rad is {residuals[worst]:+.4f} rad off the line through the "
            f"others (tolerance {references.mark_tolerance}): the joint was not at that mark, or the mark angle in "
            f"{references.path} is wrong"
        )
    stops = None
    ends = {r.target.kind: sign * (r.counts - zero) / k for r in readings if r.target.kind != "mark"}
    if ends and set(ends) != {"lower_stop", "upper_stop"}:
        raise CalibrationError(f"{joint}: record both hard stops or neither (got {', '.join(sorted(ends))})")
    if ends:
        lo, hi = sorted((ends["lower_stop"], ends["upper_stop"]))
        stops = (lo, hi)
        home = float(desc.home[desc.index(joint)])
        m = references.stop_margin
        problems = []
        if spec.lower < lo + m:
            problems.append(f"the lower limit {spec.lower:+.4f} rad is not {m} rad inside the hard stop at {lo:+.4f} rad")
        if spec.upper > hi - m:
            problems.append(f"the upper limit {spec.upper:+.4f} rad is not {m} rad inside the hard stop at {hi:+.4f} rad")
        if not lo <= home <= hi:
            problems.append(f"the home pose {home:+.4f} rad is outside the travel [{lo:+.4f}, {hi:+.4f}] rad")
        if problems:
            raise UnsafeCalibrationError(
                f"{joint}: with the fitted sign {sign:+d} and zero offset {zero}, "
                + "; ".join(problems)
                + ". Nothing written: check the marks, or narrow the limits in the calibration file first."
            )
    return JointFit(
        joint=joint,
        sign=sign,
        zero_offset=zero,
        old_sign=can.sign,
        old_zero_offset=can.zero_offset,
        counts_per_rad=k,
        measured_counts_per_rad=float(abs(slope)),
        mark_residuals=tuple(float(r) for r in residuals),
        stops=stops,
    )


def calibrate_joints(
    desc: RobotDescription, references: References, reader: CountsReader, operator: Operator, joints: tuple[str, ...] | None = None
) -> JointCalibration:
    """Run the workflow for ``joints`` (default: all, in description order): for each joint,
    ask the operator to hold it at every target, record, fit, check. Stops at the first
    joint whose result is refused, before anything is written.
    """
    names = joints or desc.joint_names
    unknown = [j for j in names if j not in desc.joint_names]
    if unknown:
        raise CalibrationError(f"unknown joint(s) {', '.join(unknown)}; joints are {', '.join(desc.joint_names)}")
    fits: dict[str, JointFit] = {}
    readings: list[Reading] = []
    warnings: list[str] = []
    for joint in names:
        joint_readings = []
        for target in targets_for(joint, references):
            operator.place(target)
            joint_readings.append(record(reader, target, references.reads, references.still_counts))
        fit = fit_joint(desc, joint, joint_readings, references)
        log.info("%s: sign %+d, zero offset %d (was %+d, %d)", joint, fit.sign, fit.zero_offset, fit.old_sign, fit.old_zero_offset)
        if fit.sign != fit.old_sign:
            warnings.append(f"{joint}: direction sign flips from {fit.old_sign:+d} to {fit.sign:+d}")
        if fit.sign == fit.old_sign and abs(fit.offset_change) > 0.1:
            warnings.append(f"{joint}: zero moves by {math.degrees(fit.offset_change):+.2f}°: check the marks before using it")
        fits[joint] = fit
        readings += joint_readings
    return JointCalibration(desc, fits, tuple(readings), tuple(warnings))
