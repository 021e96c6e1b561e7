"""PNG figures in the style of the paper's Figures 5, 10, 11, 12 and 13 (matplotlib, Agg).

matplotlib is imported inside each function so that importing the motion package stays cheap.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pinocchio as pin

from ..description import SIDES
from ..kinematics import RobotModel
from ..trajectory import JointTrajectory
from .attractor import PAPER_1D_SPEED_BOUND, Series1D
from .metrics import tool_paths

TITLES = {"improved": "improved attractor", "attractor": "attractor", "rrt": "RRT-Connect"}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_attractor_1d(series: dict[str, Series1D], path: Path) -> Path:
    """Figure 5: velocity (and position) of the 1-D models over time."""
    plt = _pyplot()
    fig, (ax_v, ax_y) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    labels = {"plain": "attractor", "tanh": "improved (tanh)", "arctan": "improved (normalised arctan)"}
    for name, s in series.items():
        ax_v.plot(s.t, s.dy, label=f"{labels.get(name, name)} (peak {s.peak_velocity:.2f} m/s)")
        ax_y.plot(s.t, s.y, label=labels.get(name, name))
    ax_v.axhline(PAPER_1D_SPEED_BOUND, color="k", ls="--", lw=0.8, label=f"{PAPER_1D_SPEED_BOUND} m/s")
    ax_v.set_ylabel("velocity ẏ [m/s]")
    ax_v.legend(fontsize=8)
    ax_y.set_ylabel("position y [m]")
    ax_y.set_xlabel("time [s]")
    ax_v.set_title("1-D attractor models (paper Fig. 5)")
    for ax in (ax_v, ax_y):
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_joint_velocities(robot: RobotModel, trajectories: dict[str, JointTrajectory], path: Path) -> Path:
    """Figure 10: joint velocity curves per model (rows) and arm (columns; torso with the left)."""
    plt = _pyplot()
    desc = robot.description
    names = list(trajectories)
    fig, axes = plt.subplots(len(names), 2, figsize=(11, 2.8 * len(names)), sharey=True, squeeze=False)
    torso = desc.index(desc.torso_joint)
    for r, name in enumerate(names):
        traj = trajectories[name]
        dq = traj.dq if traj.dq is not None else np.gradient(traj.q, traj.dt, axis=0)
        for c, side in enumerate(SIDES):
            ax = axes[r][c]
            cols = list(desc.arm_indices(side)) + ([torso] if c == 0 else [])
            for j in cols:
                ax.plot(traj.times, dq[:, j], lw=1, label=desc.joint_names[j])
            ax.set_title(f"{TITLES.get(name, name)} — {side} arm", fontsize=9)
            ax.grid(alpha=0.3)
            if c == 0:
                ax.set_ylabel("joint velocity [rad/s]")
            if r == len(names) - 1:
                ax.set_xlabel("time [s]")
            if r == 0:
                ax.legend(fontsize=6, ncol=2)
    fig.suptitle("Joint velocities under different models (paper Fig. 10)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_joint_positions(robot: RobotModel, traj: JointTrajectory, path: Path, title: str = "improved attractor") -> Path:
    """Figure 11: joint positions over time during the grasp, one panel per arm."""
    plt = _pyplot()
    desc = robot.description
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), sharey=True)
    torso = desc.index(desc.torso_joint)
    for c, side in enumerate(SIDES):
        ax = axes[c]
        for j in [torso] + list(desc.arm_indices(side)):
            ax.plot(traj.times, traj.q[:, j], label=desc.joint_names[j])
        ax.set_title(f"{side} arm", fontsize=9)
        ax.set_xlabel("time [s]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, ncol=2)
    axes[0].set_ylabel("joint angle [rad]")
    fig.suptitle(f"Joint positions during the grasp, {title} (paper Fig. 11)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _zyx(R: np.ndarray) -> tuple[float, float, float]:
    return math.atan2(R[1, 0], R[0, 0]), -math.asin(max(-1.0, min(1.0, R[2, 0]))), math.atan2(R[2, 1], R[2, 2])


def plot_tool_poses(robot: RobotModel, traj: JointTrajectory, path: Path, title: str = "improved attractor") -> Path:
    """Figure 12: tool position and ZYX orientation over time, both arms."""
    plt = _pyplot()
    poses = tool_paths(robot, traj.q)
    fig, axes = plt.subplots(2, 2, figsize=(11, 6), sharex=True)
    for c, side in enumerate(SIDES):
        P = poses[side]
        for k, axis in enumerate("xyz"):
            axes[0][c].plot(traj.times, P[:, k, 3], label=axis)
        ang = np.unwrap(np.array([_zyx(T[:3, :3]) for T in P]), axis=0)
        for k, name in enumerate(("yaw (Z)", "pitch (Y)", "roll (X)")):
            axes[1][c].plot(traj.times, ang[:, k], label=name)
        axes[0][c].set_title(f"{side} tool", fontsize=9)
        axes[1][c].set_xlabel("time [s]")
        for ax in (axes[0][c], axes[1][c]):
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
    axes[0][0].set_ylabel("position [m]")
    axes[1][0].set_ylabel("ZYX angles [rad]")
    fig.suptitle(f"End-effector pose trajectory, {title} (paper Fig. 12)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_workspace(robot: RobotModel, traj: JointTrajectory, path: Path, title: str = "improved attractor", snapshots: int = 6) -> Path:
    """Figure 13: the arms as stick figures at a few instants and the tool paths, in 3-D."""
    plt = _pyplot()
    desc = robot.description
    model, data = robot.model, robot.create_data()
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    cmap = plt.get_cmap("viridis")
    idx = np.linspace(0, len(traj) - 1, snapshots).astype(int)
    for n, i in enumerate(idx):
        pin.forwardKinematics(model, data, traj.q[i])
        pin.updateFramePlacements(model, data)
        for side in SIDES:
            jids = [model.getJointId(desc.joint_names[j]) for j in desc.chain_indices(side)]
            pts = [data.oMi[j].translation for j in jids] + [data.oMf[robot.tool_frame_ids[side]].translation]
            pts = np.array(pts)
            ax.plot(pts[:, 0], pts[:, 1], pts[:, 2], "-o", ms=2, lw=1.2, color=cmap(n / max(1, snapshots - 1)))
    poses = tool_paths(robot, traj.q)
    for side in SIDES:
        P = poses[side][:, :3, 3]
        ax.plot(P[:, 0], P[:, 1], P[:, 2], "r-", lw=1.5)
    ax.set_box_aspect(np.ptp(np.array([ax.get_xlim3d(), ax.get_ylim3d(), ax.get_zlim3d()]), axis=1))  # metres look like metres
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title(f"Arm motion in the workspace, {title} (paper Fig. 13)\n(colour: early → late; red: tool paths)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
