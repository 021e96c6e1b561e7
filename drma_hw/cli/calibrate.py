"""``drma-hw calibrate kinematics|synthesize|joints``: calibrate the robot from measurements.

Results always go to a NEW calibration file next to the current one (or ``--out``);
``--write`` replaces the current file after copying it to a timestamped backup. The diff of
what changed is printed either way; ``--dry-run`` only prints it.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from ..calibrate.writer import CalibrationUpdate
    from ..description import RobotDescription

from ._common import emit, robot_description, seed_arg, table


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("calibrate", help="calibrate joint offsets, directions and kinematics from measurements")
    csub = p.add_subparsers(dest="calibrate_command", metavar="ACTION", required=True)

    kin = csub.add_parser("kinematics", help="fit joint offsets (and D-H lengths) to measured tool positions (CSV)")
    kin.add_argument("data", type=Path, metavar="DATA.csv", help="joint readings + measured tip positions (see docs/calibration.md)")
    kin.add_argument("--dh", action="store_true", help="also fit the D-H lengths a and d of the measured arms")
    kin.add_argument("--fit-frame", action="store_true", help="positions are in an unknown device frame (tracker, camera): fit it")
    kin.add_argument("--fix", action="append", default=[], metavar="PARAM", help="hold a parameter (or glob, e.g. 'a.*') at its file value; repeatable")
    kin.add_argument("--truth", type=Path, metavar="FILE.json", help="rehearsal: compare with the true errors of `synthesize --truth`")
    _output_args(kin)
    kin.set_defaults(func=cmd_kinematics)

    jnt = csub.add_parser("joints", help="fit encoder zero offsets and direction signs from readings at reference marks")
    jnt.add_argument(
        "--backend", required=True, metavar="vcan|CHANNEL", help="vcan: rehearse on emulated drives; otherwise the SocketCAN channel of the robot (e.g. can0)"
    )
    jnt.add_argument("--references", type=Path, metavar="FILE", help="reference marks (default calibration/joint_references.toml)")
    jnt.add_argument("--joint", action="append", default=[], metavar="NAME", help="calibrate only this joint; repeatable")
    jnt.add_argument(
        "--emulate-errors", type=int, metavar="SEED", help="vcan only: emulated drives get random zero offsets (±0.05 rad) and three flipped signs"
    )
    _output_args(jnt)
    jnt.set_defaults(func=cmd_joints)

    syn = csub.add_parser("synthesize", help="write rehearsal data: a perturbed robot measured with noise")
    syn.add_argument("out", type=Path, metavar="OUT.csv")
    syn.add_argument("--samples", type=int, default=60, help="samples per measured arm (default 60)")
    syn.add_argument("--sides", default="left,right", help="arms to measure (default left,right)")
    syn.add_argument("--noise-mm", type=float, default=0.5, help="measurement noise per coordinate, mm (default 0.5)")
    syn.add_argument("--offset-deg", type=float, default=0.5, help="1σ of the true joint offset errors, deg (default 0.5)")
    syn.add_argument("--length-mm", type=float, default=1.0, help="1σ of the true D-H length errors, mm (default 1; 0: none)")
    syn.add_argument("--seed", type=seed_arg, default=0, help="seed of the true errors and the noise (default 0)")
    syn.add_argument("--truth", type=Path, help="also write the true errors as JSON here")
    syn.set_defaults(func=cmd_synthesize)


def _output_args(p: argparse.ArgumentParser) -> None:
    g = p.add_mutually_exclusive_group()
    g.add_argument("-o", "--out", type=Path, metavar="FILE", help="new calibration file (default: <current>.calibrated-<UTC>.toml)")
    g.add_argument("--write", action="store_true", help="replace the current calibration file (a timestamped backup is kept)")
    g.add_argument("--dry-run", action="store_true", help="only print the diff; write nothing")


def _save(args: argparse.Namespace, desc: RobotDescription, update: CalibrationUpdate) -> dict:
    """Render, diff and (unless --dry-run) save an update; returns what happened."""
    from ..calibrate.writer import render_update, save_calibration

    if update.empty:
        return {"changed": False, "diff": "", "written": None, "backup": None}
    rendered = render_update(desc.path, update)
    out = {"changed": True, "diff": rendered.diff, "written": None, "backup": None}
    if not args.dry_run:
        saved = save_calibration(rendered, output=args.out, write=args.write)
        out["written"], out["backup"] = str(saved.path), (str(saved.backup) if saved.backup else None)
    return out


def _save_text(saved: dict) -> list[str]:
    if not saved["changed"]:
        return ["", "no change to the calibration file"]
    text = ["", "changes to the calibration file:", saved["diff"].rstrip("\n")]
    if saved["written"] is None:
        text.append("dry run: nothing written")
    else:
        text.append(f"wrote {saved['written']}" + (f" (previous file kept as {saved['backup']})" if saved["backup"] else ""))
        if saved["backup"] is None:
            text.append("review it, then load it with --robot FILE, or re-run with --write to replace the current file")
    return text


def _fmt(value: float, unit: str) -> str:
    return f"{value * 1e3:+.3f} m{unit}"


def cmd_kinematics(args: argparse.Namespace) -> int:
    from datetime import datetime, timezone

    from ..calibrate.kinematic import calibrate_kinematics
    from ..calibrate.measurements import read_csv

    desc = robot_description(args)
    data = read_csv(args.data, desc)
    result = calibrate_kinematics(desc, data, dh=args.dh, fit_frame=args.fit_frame, fix=tuple(args.fix))
    note = (
        f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC drma-hw calibrate kinematics {args.data.name}: "
        f"{result.n_samples} samples, RMS {result.rms_before * 1e3:.3f} -> {result.rms_after * 1e3:.3f} mm per coordinate"
    )
    saved = _save(args, desc, result.update(note))

    params = [
        {"name": fp.name, "unit": fp.parameter.unit, "file": fp.parameter.nominal, "correction": fp.correction, "value": fp.value, "std": fp.std}
        for fp in result.parameters
    ]
    data_out = {
        "data": str(args.data),
        "samples": result.n_samples,
        "poses": result.n_poses,
        "rms_before_m": result.rms_before,
        "rms_after_m": result.rms_after,
        "max_before_m": result.max_before,
        "max_after_m": result.max_after,
        "noise_estimate_m": result.noise_estimate,
        "condition": result.condition,
        "parameters": params,
        "held": result.held,
        "warnings": list(result.warnings),
        "device_frame": result.frame,
        **saved,
    }
    truth = _truth(args.truth) if args.truth else None
    rows = []
    for fp, entry in zip(result.parameters, params):
        u = fp.parameter.unit
        extra = f"{math.degrees(fp.correction):+.4f}°" if fp.parameter.kind == "offset" else ""
        row = [
            fp.name,
            f"{fp.parameter.nominal:+.5f} {u}" if fp.parameter.kind in ("a", "d") else "",
            _fmt(fp.correction, u),
            f"{fp.std * 1e3:.3f} m{u}",
            extra,
        ]
        if truth is not None:
            true = truth.get(fp.name)
            entry["true"] = true
            row += ["", ""] if true is None else [_fmt(true, u), f"{(fp.correction - true) / fp.std:+.1f}"]
        rows.append(row)
    text = [
        f"kinematic calibration of {desc.path} from {args.data}: {result.n_samples} samples at {result.n_poses} poses",
        f"residual RMS per coordinate: {result.rms_before * 1e3:.3f} mm before, {result.rms_after * 1e3:.3f} mm after "
        f"(largest {result.max_before * 1e3:.3f} -> {result.max_after * 1e3:.3f} mm); noise estimate {result.noise_estimate * 1e3:.3f} mm; "
        f"condition {result.condition:.3g}",
        "",
        table(rows, ["parameter", "file value", "correction", "1σ", ""] + (["true", "error/σ"] if truth is not None else [])),
    ]
    if result.held:
        text += ["", "held at the file value (not identifiable):" if not args.fix else "held at the file value:"]
        for n, why in result.held.items():
            true = truth.get(n) if truth is not None else None
            text.append(f"  {n}: {why}" + ("" if true is None else f" [true error {_fmt(true, 'rad' if n.startswith('offset') else 'm')}]"))
    if result.frame is not None:
        import pinocchio as pin

        x, y, z = result.frame[:3, 3]
        r, p_, yw = pin.rpy.matrixToRpy(result.frame[:3, :3])
        text.append(f"\ndevice frame in world: xyz = ({x:+.4f}, {y:+.4f}, {z:+.4f}) m, rpy = ({r:+.4f}, {p_:+.4f}, {yw:+.4f}) rad")
    if result.warnings:
        text += ["", "warnings:"] + [f"  {w}" for w in result.warnings]
    text += _save_text(saved)
    emit(args, data_out, "\n".join(text))
    return 0


def _truth(path: Path) -> dict[str, float]:
    """Parameter name -> true correction, from the JSON `calibrate synthesize --truth` writes."""
    from ..calibrate.errors import CalibrationError

    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
        out = {f"offset.{j}": float(v) for j, v in raw["offsets"].items()}
        out.update({f"{k}.{j}": float(v) for j, e in raw["lengths"].items() for k, v in e.items()})
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise CalibrationError(f"{path}: not a truth file written by `calibrate synthesize --truth`: {exc}") from None
    return out


def cmd_synthesize(args: argparse.Namespace) -> int:
    import numpy as np

    from ..calibrate.errors import CalibrationError
    from ..calibrate.measurements import write_csv
    from ..calibrate.synthetic import random_errors, synthesize
    from ..description import SIDES

    desc = robot_description(args)
    sides = tuple(s.strip() for s in args.sides.split(",") if s.strip())
    bad = [s for s in sides if s not in SIDES]
    if bad or not sides:
        raise CalibrationError(f"--sides: {', '.join(bad) or 'nothing'} is not a list of {', '.join(SIDES)}")
    if args.samples < 1 or args.noise_mm < 0 or args.offset_deg < 0 or args.length_mm < 0:
        raise CalibrationError("--samples must be ≥ 1 and --noise-mm, --offset-deg, --length-mm ≥ 0")
    if args.out.exists():
        raise CalibrationError(f"{args.out} already exists; not overwriting it")
    rng = np.random.default_rng(args.seed)
    errors = random_errors(desc, rng, sides=sides, offset_sigma=math.radians(args.offset_deg), length_sigma=args.length_mm * 1e-3, dh=args.length_mm > 0)
    data = synthesize(desc, errors, rng, n_per_side=args.samples, sides=sides, noise=args.noise_mm * 1e-3)
    write_csv(
        args.out,
        desc,
        data,
        comment=f"synthetic: drma-hw calibrate synthesize --seed {args.seed} --noise-mm {args.noise_mm} "
        f"--offset-deg {args.offset_deg} --length-mm {args.length_mm}\nreadings through {desc.path}",
    )
    if args.truth:
        args.truth.write_text(json.dumps(errors.as_dict(), indent=2) + "\n", encoding="utf-8")
    emit(
        args,
        {"output": str(args.out), "samples": len(data), "truth": errors.as_dict()},
        f"wrote {len(data)} synthetic measurements to {args.out}" + (f", true errors to {args.truth}" if args.truth else ""),
    )
    return 0


class _PromptOperator:
    """A person at the robot, prompted on the terminal (the only place that reads stdin)."""

    def place(self, target: Any) -> None:
        import sys

        sys.stderr.write(target.describe() + " — press Enter when it is there, Ctrl-C to abort: ")
        sys.stderr.flush()
        if sys.stdin.readline() == "":
            raise KeyboardInterrupt  # stdin closed: nobody is there to hold the joints


def cmd_joints(args: argparse.Namespace) -> int:
    import os
    from datetime import datetime, timezone

    import can
    import numpy as np

    from ..calibrate.encoders import SdoCountsReader
    from ..calibrate.errors import CalibrationError
    from ..calibrate.joints import calibrate_joints, load_references
    from ..errors import BackendError

    desc = robot_description(args)
    refs = load_references(desc, args.references)
    if args.emulate_errors is not None and args.backend != "vcan":
        raise CalibrationError("--emulate-errors only applies to --backend vcan")
    owned: list[can.BusABC] = []  # every bus opened here, shut down in the finally below
    emulator = None
    try:
        if args.backend == "vcan":
            from ..calibrate.rehearsal import EmulatedHands, perturbed_encoders
            from ..can.emulator import emulate_drives

            truth = desc if args.emulate_errors is None else perturbed_encoders(desc, np.random.default_rng(args.emulate_errors))
            channel = f"drma-calibrate-{os.getpid()}"  # private virtual channel: no other process hears it
            owned.append(can.Bus(interface="virtual", channel=channel))
            emulator = emulate_drives(owned[-1], truth)
            owned.append(can.Bus(interface="virtual", channel=channel))
            buses = {"vcan": owned[-1]}
            operator = EmulatedHands(emulator)
        else:
            channels = sorted(desc.buses)
            if len(channels) > 1 and args.backend not in channels:
                raise CalibrationError(f"--backend {args.backend}: the robot uses channels {', '.join(channels)}; name one of them")
            buses = {}
            for name in channels if len(channels) > 1 else [args.backend]:
                try:
                    owned.append(can.Bus(interface="socketcan", channel=name))
                except (OSError, can.CanError) as exc:
                    raise BackendError(f"cannot open CAN channel {name!r}: {exc} (is the interface up? `ip link show {name}`)") from None
                buses[name] = owned[-1]
            operator = _PromptOperator()
        with SdoCountsReader(desc, buses) as reader:
            reader.check_disabled()
            result = calibrate_joints(desc, refs, reader, operator, tuple(args.joint) or None)
    finally:
        if emulator is not None:
            emulator.stop()
        for bus in owned:
            bus.shutdown()

    note = f"{datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC drma-hw calibrate joints --backend {args.backend}: {len(result.fits)} joints"
    saved = _save(args, desc, result.update(note))
    fits = []
    rows = []
    for fit in result.fits.values():
        fits.append(
            {
                "joint": fit.joint,
                "sign": fit.sign,
                "zero_offset": fit.zero_offset,
                "old_sign": fit.old_sign,
                "old_zero_offset": fit.old_zero_offset,
                "offset_change_rad": fit.offset_change,
                "measured_counts_per_rad": fit.measured_counts_per_rad,
                "counts_per_rad": fit.counts_per_rad,
                "max_mark_residual_rad": max(abs(r) for r in fit.mark_residuals),
                "stops": fit.stops,
            }
        )
        stops = f"[{fit.stops[0]:+.3f}, {fit.stops[1]:+.3f}]" if fit.stops else ""
        rows.append(
            [
                fit.joint,
                f"{fit.old_sign:+d} -> {fit.sign:+d}" if fit.sign != fit.old_sign else f"{fit.sign:+d}",
                f"{fit.old_zero_offset} -> {fit.zero_offset}" if fit.zero_offset != fit.old_zero_offset else str(fit.zero_offset),
                f"{math.degrees(fit.offset_change):+.3f}°" if fit.sign == fit.old_sign else "",
                f"{max(abs(r) for r in fit.mark_residuals) * 1e3:.3f} mrad",
                stops,
            ]
        )
    text = [
        f"joint calibration of {desc.path} on --backend {args.backend} (marks from {refs.path})",
        "",
        table(rows, ["joint", "sign", "zero offset (counts)", "offset (true − old)", "worst mark", "hard stops (rad)"]),
    ]
    if result.warnings:
        text += ["", "warnings:"] + [f"  {w}" for w in result.warnings]
    text += _save_text(saved)
    emit(args, {"backend": args.backend, "joints": fits, "warnings": list(result.warnings), **saved}, "\n".join(text))
    return 0
