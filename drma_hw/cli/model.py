"""``drma-hw model show|export``: inspect and export the robot description."""

from __future__ import annotations

import argparse
from pathlib import Path


from ._common import emit, robot_description, table


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("model", help="show or export the robot model")
    msub = p.add_subparsers(dest="model_command", metavar="ACTION", required=True)
    show = msub.add_parser("show", help="joints, limits, frames and the home pose FK")
    show.set_defaults(func=cmd_show)
    exp = msub.add_parser("export", help="write the robot as URDF or MJCF")
    exp.add_argument("--format", choices=("urdf", "mjcf"), required=True)
    exp.add_argument("-o", "--out", metavar="FILE", required=True, type=Path)
    exp.set_defaults(func=cmd_export)


def cmd_show(args: argparse.Namespace) -> int:
    from ..kinematics import build_model, tool_poses
    import pinocchio as pin

    desc = robot_description(args)
    robot = build_model(desc)
    poses = tool_poses(robot, robot.create_data(), desc.home)
    joints = []
    for j, h in zip(desc.joints, desc.home):
        joints.append(
            {
                "name": j.name,
                "lower": j.lower,
                "upper": j.upper,
                "home": float(h),
                "velocity": j.velocity,
                "acceleration": j.acceleration,
                "jerk": j.jerk,
                "channel": j.can.channel,
                "node_id": j.can.node_id,
                "counts_per_rad": j.can.counts_per_rad,
                "sign": j.can.sign,
                "zero_offset": j.can.zero_offset,
            }
        )
    home_fk = {}
    for side, T in poses.items():
        home_fk[side] = {"frame": f"{side}_tool", "xyz": T[:3, 3], "rpy": pin.rpy.matrixToRpy(T[:3, :3])}
    data = {
        "robot": desc.name,
        "file": str(desc.path),
        "joints": joints,
        "home_fk": home_fk,
        "frames": [link.name for link in robot.links],
        "suction": {"channel": desc.suction.channel, "node_id": desc.suction.node_id},
    }
    rows = [
        [
            j["name"],
            f"{j['lower']:+.3f}",
            f"{j['upper']:+.3f}",
            f"{j['home']:+.3f}",
            f"{j['velocity']:.2f}",
            f"{j['acceleration']:.1f}",
            f"{j['jerk']:.0f}",
            f"{j['channel']}:{j['node_id']}",
        ]
        for j in joints
    ]
    text = [
        f"robot {desc.name} from {desc.path}",
        "",
        table(rows, ["joint", "lower", "upper", "home", "vel", "acc", "jerk", "node"]),
        "",
        "frames: " + ", ".join(data["frames"]),
        "",
        "home pose FK (world frame, m / rad roll-pitch-yaw):",
    ]
    for fk in home_fk.values():
        x, y, z = fk["xyz"]
        r, p, yw = fk["rpy"]
        text.append(f"  {fk['frame']:<11} xyz = ({x:+.4f}, {y:+.4f}, {z:+.4f})  rpy = ({r:+.4f}, {p:+.4f}, {yw:+.4f})")
    text.append(f"  table top at z = {desc.table.center[2] + desc.table.size[2] / 2:.3f} m")
    emit(args, data, "\n".join(text))
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    desc = robot_description(args)
    if args.format == "urdf":
        from ..urdf import robot_urdf

        text = robot_urdf(desc)
    else:
        from ..mjcf import robot_mjcf

        text = robot_mjcf(desc)
    out: Path = args.out
    if out.parent and not out.parent.exists():
        raise OSError(f"cannot write {out}: directory {out.parent} does not exist")
    out.write_text(text, encoding="utf-8")
    emit(args, {"format": args.format, "output": str(out), "bytes": len(text)}, f"wrote {args.format.upper()} to {out} ({len(text)} bytes)")
    return 0
