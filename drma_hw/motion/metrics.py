"""Smoothness and efficiency metrics of a joint trajectory, for the planner comparison.

- peak joint speed   max over joints and samples of |q̇| [rad/s]
- RMS jerk           √(mean over samples of ‖q⃛‖²), q⃛ by finite differences [rad/s³]
- SPARC              spectral arc length of the joint-space speed profile ‖q̇(t)‖
                     (Balasubramanian, Melendez-Calderon, Roby-Brami, Burdet, "On the analysis
                     of movement smoothness", J NeuroEng Rehabil 12:112, 2015); closer to 0
                     is smoother; dimensionless. Written out here: no maintained package
                     ships it, and it is twenty lines of FFT.
- time to converge   first time after which every tool stays within its tolerance [s]
- path length        joint space Σ‖Δq‖ [rad] and per tool Σ‖Δp‖ [m]
- planning time      wall clock of the planner [s] (passed in; it is not in the trajectory)
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import pinocchio as pin

from ..description import SIDES
from ..kinematics import RobotModel
from ..trajectory import JointTrajectory


def sparc(speed: np.ndarray, fs: float, *, pad_level: int = 4, cutoff: float = 10.0, amplitude_threshold: float = 0.05) -> float:
    """Spectral arc length of a speed profile sampled at ``fs`` Hz (Balasubramanian 2015).

    The magnitude spectrum (zero-padded, normalised to its peak) is cut at ``cutoff`` Hz and
    at the last frequency above ``amplitude_threshold``; SPARC is minus the arc length of
    that curve with the frequency axis normalised to [0, 1]. A motion at rest scores 0.
    """
    v = np.asarray(speed, dtype=float)
    if v.size < 2 or not np.any(v > 0):
        return 0.0
    nfft = int(2 ** (math.ceil(math.log2(v.size)) + pad_level))
    freq = np.arange(nfft) * fs / nfft
    mag = np.abs(np.fft.fft(v, nfft))
    mag /= mag.max()
    keep = freq <= cutoff
    f_sel, m_sel = freq[keep], mag[keep]
    above = np.flatnonzero(m_sel >= amplitude_threshold)
    f_sel, m_sel = f_sel[above[0] : above[-1] + 1], m_sel[above[0] : above[-1] + 1]
    if f_sel.size < 2:
        return 0.0
    df = np.diff(f_sel) / (f_sel[-1] - f_sel[0])
    return -float(np.sum(np.sqrt(df**2 + np.diff(m_sel) ** 2)))


def time_to_converge(times: np.ndarray, errors: np.ndarray, tolerances: np.ndarray) -> float:
    """First time after which every column of ``errors`` (N×m) stays within its tolerance
    (inf if the last sample is still outside)."""
    outside = np.flatnonzero(np.any(np.asarray(errors) > np.asarray(tolerances), axis=1))
    if outside.size == 0:
        return 0.0
    last = int(outside[-1])
    return math.inf if last == len(times) - 1 else float(times[last + 1])


def tool_errors(robot: RobotModel, q: np.ndarray, goals: dict[str, np.ndarray], orientation: str = "full") -> np.ndarray:
    """N×(2·len(goals)) position [m] and rotation [rad] errors of each tool to its goal along ``q``."""
    data = robot.create_data()
    out = np.empty((len(q), 2 * len(goals)))
    for i, qi in enumerate(q):
        pin.forwardKinematics(robot.model, data, qi)
        for k, (side, G) in enumerate(goals.items()):
            T = pin.updateFramePlacement(robot.model, data, robot.tool_frame_ids[side]).homogeneous
            out[i, 2 * k] = np.linalg.norm(G[:3, 3] - T[:3, 3])
            if orientation == "axis":
                out[i, 2 * k + 1] = math.acos(max(-1.0, min(1.0, float(T[:3, 2] @ G[:3, 2]))))
            elif orientation == "full":
                out[i, 2 * k + 1] = float(np.linalg.norm(pin.log3(T[:3, :3].T @ G[:3, :3])))
            else:
                out[i, 2 * k + 1] = 0.0
    return out


def tool_paths(robot: RobotModel, q: np.ndarray) -> dict[str, np.ndarray]:
    """N×4×4 world pose of each tool along ``q``."""
    data = robot.create_data()
    out = {s: np.empty((len(q), 4, 4)) for s in SIDES}
    for i, qi in enumerate(q):
        pin.forwardKinematics(robot.model, data, qi)
        for s in SIDES:
            out[s][i] = pin.updateFramePlacement(robot.model, data, robot.tool_frame_ids[s]).homogeneous
    return out


@dataclass(frozen=True)
class MotionMetrics:
    """The comparison table's row for one trajectory (units in the field comments)."""

    duration: float  # s
    peak_joint_speed: float  # rad/s
    rms_jerk: float  # rad/s³
    sparc: float  # dimensionless, ≤ 0, closer to 0 = smoother
    time_to_converge: float  # s (inf: never)
    joint_path_length: float  # rad
    tool_path_length: dict[str, float]  # m per tool
    planning_time: float  # s (nan if unknown)

    def as_dict(self) -> dict:
        return asdict(self)


def trajectory_metrics(
    traj: JointTrajectory,
    robot: RobotModel | None = None,
    goals: dict[str, np.ndarray] | None = None,
    *,
    planning_time: float = math.nan,
    position_tolerance: float = 1e-3,
    rotation_tolerance: float = 1e-2,
    orientation: str = "full",
) -> MotionMetrics:
    """Metrics of a trajectory. Tool path lengths need ``robot``; time to converge needs
    ``robot`` and ``goals`` (else it is the trajectory's duration)."""
    q, dt = traj.q, traj.dt
    dq = traj.dq if traj.dq is not None else np.gradient(q, dt, axis=0)
    speed = np.linalg.norm(dq, axis=1)
    if len(q) >= 4:
        jerk = np.diff(q, n=3, axis=0) / dt**3
        rms_jerk = float(np.sqrt(np.mean(np.sum(jerk**2, axis=1))))
    else:
        rms_jerk = 0.0
    joint_length = float(np.sum(np.linalg.norm(np.diff(q, axis=0), axis=1)))
    tool_length: dict[str, float] = {}
    ttc = traj.duration
    if robot is not None:
        paths = tool_paths(robot, q)
        tool_length = {s: float(np.sum(np.linalg.norm(np.diff(paths[s][:, :3, 3], axis=0), axis=1))) for s in SIDES}
        if goals:
            errs = tool_errors(robot, q, goals, orientation)
            tol = np.tile([position_tolerance, rotation_tolerance], len(goals))
            ttc = time_to_converge(traj.times, errs, tol)
    return MotionMetrics(
        duration=traj.duration,
        peak_joint_speed=float(np.max(np.abs(dq))),
        rms_jerk=rms_jerk,
        sparc=sparc(speed, 1.0 / dt),
        time_to_converge=ttc,
        joint_path_length=joint_length,
        tool_path_length=tool_length,
        planning_time=planning_time,
    )
