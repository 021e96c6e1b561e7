"""Write calibration results into a new calibration TOML, safely.

Why tomlkit and not tomli_w: the calibration file is commented by hand (frames, conventions,
why a number is what it is). tomli_w would rewrite it from a dict and drop every comment;
tomlkit edits the values in place and leaves the rest of the text as it was, so the diff a
reviewer sees is exactly the changed numbers.

Safety net, in order:

1. the edited text is parsed back with ``tomllib`` and must equal the old document with
   exactly the requested values changed (nothing else moved);
2. it must pass :func:`drma_hw.description.parse_description` (the loader's validation);
3. it goes to a NEW file by default; replacing the current file needs ``write=True``, which
   first copies the current file to a timestamped backup and then replaces it atomically;
4. the written file is loaded again with :func:`load_description`.
"""

from __future__ import annotations

import difflib
import logging
import os
import tempfile
import tomllib
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import tomlkit

from ..description import RobotDescription, load_description, parse_description
from ..errors import DescriptionError
from .errors import CalibrationError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CalibrationUpdate:
    """Values to change in a calibration file. Units as in the file (counts, m)."""

    zero_offsets: dict[str, int] = field(default_factory=dict)  # joint -> encoder counts at q = 0
    signs: dict[str, int] = field(default_factory=dict)  # joint -> +1 / −1
    dh: dict[str, dict[str, float]] = field(default_factory=dict)  # joint -> {"a": m, "d": m}
    note: str = ""  # one line appended to the file as a comment (what produced the change)

    @property
    def empty(self) -> bool:
        return not (self.zero_offsets or self.signs or self.dh)


@dataclass(frozen=True)
class RenderedCalibration:
    """A validated new calibration text and the diff against the current one."""

    source: Path
    old_text: str
    text: str
    diff: str
    description: RobotDescription


@dataclass(frozen=True)
class SavedCalibration:
    path: Path  # where the new calibration was written
    backup: Path | None  # copy of the replaced file (only with write=True)


def _apply_plain(raw: dict[str, Any], update: CalibrationUpdate, source: Path) -> None:
    """Apply ``update`` to a plain dict (the expected result) — also checks every key exists."""
    for table, values in (("zero_offset", update.zero_offsets), ("sign", update.signs)):
        for joint, value in values.items():
            try:
                can = raw["joints"][joint]["can"]
            except (KeyError, TypeError):
                raise CalibrationError(f"{source}: no [joints.{joint}] table with a can mapping to update") from None
            if table not in can:
                raise CalibrationError(f"{source}: joints.{joint}.can has no {table} to update")
            can[table] = value
    for joint, lengths in update.dh.items():
        row = _find_row(raw, joint)
        if row is None:
            raise CalibrationError(f"{source}: no D-H row for joint {joint!r} in [arms.*] dh")
        for key, value in lengths.items():
            if key not in ("a", "d"):
                raise CalibrationError(f"only D-H a and d can be calibrated, not {key!r}")
            row[key] = value


def _find_row(doc: Any, joint: str) -> Any:
    for arm in doc.get("arms", {}).values():
        for row in arm.get("dh", []):
            if row.get("joint") == joint:
                return row
    return None


def render_update(current: str | Path, update: CalibrationUpdate) -> RenderedCalibration:
    """The current file with ``update`` applied, comments and layout kept, validated.

    Raises:
        DescriptionError: the current file does not load, or the result does not validate.
        CalibrationError: a value to update does not exist in the file, or the edit changed
            something it should not have (never expected; it guards the text editing).
    """
    source = Path(current)
    load_description(source)  # the starting point must itself be valid
    # Lengths are written to 0.1 µm; round once so the written and the expected values agree.
    update = replace(update, dh={j: {k: float(_length_text(v)) for k, v in e.items()} for j, e in update.dh.items()})
    old_text = source.read_text(encoding="utf-8")
    expected = tomllib.loads(old_text)
    _apply_plain(expected, update, source)

    doc = tomlkit.parse(old_text)
    for joint, z in update.zero_offsets.items():
        doc["joints"][joint]["can"]["zero_offset"] = int(z)
    for joint, s in update.signs.items():
        doc["joints"][joint]["can"]["sign"] = int(s)
    for joint, lengths in update.dh.items():
        row = _find_row(doc, joint)
        for key, value in lengths.items():
            row[key] = _length_item(float(value))
    text = tomlkit.dumps(doc)
    if update.note and not update.empty:
        text = text.rstrip("\n") + "\n\n" + "".join(f"# {line}\n" for line in update.note.splitlines())

    if tomllib.loads(text) != expected:
        raise CalibrationError(f"{source}: editing the file changed more than the calibrated values; nothing written")
    try:
        description = parse_description(tomllib.loads(text), source)
    except DescriptionError as exc:
        raise CalibrationError(f"the calibrated file would not validate, nothing written: {exc.problem} (at {exc.key})") from None
    diff = "".join(difflib.unified_diff(old_text.splitlines(True), text.splitlines(True), str(source), f"{source} (calibrated)"))
    return RenderedCalibration(source=source, old_text=old_text, text=text, diff=diff, description=description)


def _length_text(value: float) -> str:
    """A length in fixed point to 0.1 µm (1e-5 m reads badly as ``1e-05``)."""
    raw = f"{value:.7f}".rstrip("0")
    raw = raw + "0" if raw.endswith(".") else raw
    return "0.0" if raw == "-0.0" else raw


def _length_item(value: float) -> Any:
    raw = _length_text(value)
    return tomlkit.items.Float(float(raw), tomlkit.items.Trivia(), raw)


def timestamp(now: datetime | None = None) -> str:
    """UTC timestamp used in new and backup file names, e.g. 20261213T150501Z."""
    return (now or datetime.now(timezone.utc)).astimezone(timezone.utc).strftime("%Y%m%dT%H%M%SZ")


def save_calibration(rendered: RenderedCalibration, *, output: str | Path | None = None, write: bool = False, now: datetime | None = None) -> SavedCalibration:
    """Write a rendered calibration.

    Without ``write`` it goes to ``output`` or, by default, ``<stem>.calibrated-<UTC>.toml`` next
    to the current file; an existing file is never overwritten. With ``write`` the current file
    is first copied to ``<stem>.backup-<UTC>.toml`` and then replaced atomically.

    Raises:
        CalibrationError: the target exists, is the current file without ``write``, or the
            current file changed on disk since the update was rendered.
    """
    source = rendered.source
    stamp = timestamp(now)
    if source.read_text(encoding="utf-8") != rendered.old_text:
        raise CalibrationError(f"{source} changed on disk since the calibration was computed; run it again")
    if write:
        if output is not None and Path(output).resolve() != source.resolve():
            raise CalibrationError("--write replaces the current calibration file; do not combine it with --out")
        backup = source.with_name(f"{source.stem}.backup-{stamp}{source.suffix}")
        _write_new(backup, rendered.old_text)
        fd, tmp = tempfile.mkstemp(prefix=f".{source.name}.", dir=source.parent)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                fh.write(rendered.text)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, source)  # atomic on POSIX: readers see the old or the new file, never half
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        load_description(source)
        log.info("replaced %s (backup %s)", source, backup)
        return SavedCalibration(path=source, backup=backup)
    target = Path(output) if output is not None else source.with_name(f"{source.stem}.calibrated-{stamp}{source.suffix}")
    if target.resolve() == source.resolve():
        raise CalibrationError(f"{target} is the current calibration file: pass --write to replace it (a backup is kept)")
    _write_new(target, rendered.text)
    load_description(target)
    log.info("wrote %s", target)
    return SavedCalibration(path=target, backup=None)


def _write_new(path: Path, text: str) -> None:
    try:
        with open(path, "x", encoding="utf-8") as fh:  # "x": fail rather than overwrite
            fh.write(text)
    except FileExistsError:
        raise CalibrationError(f"{path} already exists; not overwriting it (choose another --out)") from None
