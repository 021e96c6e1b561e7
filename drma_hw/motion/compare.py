"""The paper's §3.4 comparison: one grasp planned by the improved attractor, the plain
attractor and RRT-Connect, every result passed through the limit stage and measured.

Used by ``drma-hw motion compare`` and ``benchmarks/bench_motion.py``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..collision import CollisionChecker
from ..description import SIDES
from ..errors import PlanningError
from ..kinematics import RobotModel, tool_poses
from ..trajectory import JointTrajectory
from .limits import DEFAULT_PERIOD
from .metrics import MotionMetrics, trajectory_metrics
from .planner import AttractorParams, CartesianPlan, Orientation, plan_cartesian
from .rrt import RRTPlan, plan_rrt
from .timescale import TimeScaling, timed_trajectory

MODELS = ("improved", "attractor", "rrt")


def grasp_goals(robot: RobotModel, q: np.ndarray, *, forward: float = 0.12, down: float = 0.10, sides: tuple[str, ...] = SIDES) -> dict[str, np.ndarray]:
    """Goal poses in front of each tool: ``forward`` m along world x and ``down`` m lower than
    at ``q``, suction cup pointing straight down (tool z = −world z, tool x = −world x)."""
    poses = tool_poses(robot, robot.create_data(), q)
    down_R = np.diag([-1.0, 1.0, -1.0])
    goals = {}
    for side in sides:
        G = np.eye(4)
        G[:3, :3] = down_R
        G[:3, 3] = poses[side][:3, 3] + np.array([forward, 0.0, -down])
        goals[side] = G
    return goals


@dataclass(frozen=True)
class ModelRun:
    """One planner's result in the comparison."""

    name: str
    success: bool
    reason: str
    trajectory: JointTrajectory | None = field(repr=False)  # limited, at the control period
    planning_time: float  # s, the planner alone
    limit_time: float  # s, the ruckig stage (0 for RRT: it is timed by ruckig inside the planner)
    metrics: MotionMetrics | None
    plan: CartesianPlan | RRTPlan | None = field(repr=False, default=None)

    def as_dict(self) -> dict:
        out = {"success": self.success, "reason": self.reason, "planning_time": self.planning_time, "limit_time": self.limit_time}
        if self.metrics is not None:
            out.update(self.metrics.as_dict())
        if isinstance(self.plan, CartesianPlan):
            out["real_time_factor"] = self.plan.duration / self.planning_time if self.planning_time > 0 else float("inf")
            out["planned_duration"] = self.plan.duration
            # On the planner's own clock (the paper's gains): where the models differ. Timed to
            # the limits, both reach the same fraction of them, so their streamed peaks are equal.
            out["planned_peak_joint_speed"] = float(np.abs(self.plan.dq).max())
        elif isinstance(self.plan, RRTPlan) and self.trajectory is not None:
            out["real_time_factor"] = self.trajectory.duration / self.planning_time if self.planning_time > 0 else float("inf")
            out["waypoints"] = int(len(self.plan.path))
            out["collision_checks"] = self.plan.collision_checks
        return _finite_or_none(out)


def _finite_or_none(value):
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _attractor_run(
    name: str,
    robot: RobotModel,
    q0: np.ndarray,
    goals: dict[str, np.ndarray],
    params: AttractorParams,
    orientation: Orientation,
    period: float,
    timing: TimeScaling | None,
) -> ModelRun:
    plan = plan_cartesian(robot, q0, goals, params, orientation=orientation)
    if not plan.success:
        return ModelRun(name, False, plan.reason, None, plan.planning_time, 0.0, None, plan)
    t = time.perf_counter()
    traj = timed_trajectory(robot.description, plan.q, plan.dt, timing, period, label=name)
    limit_time = time.perf_counter() - t
    m = trajectory_metrics(
        traj,
        robot,
        goals,
        planning_time=plan.planning_time,
        position_tolerance=params.position_tolerance,
        rotation_tolerance=params.rotation_tolerance,
        orientation=orientation,
    )
    return ModelRun(name, True, plan.reason, traj, plan.planning_time, limit_time, m, plan)


def compare_planners(
    robot: RobotModel,
    q0: np.ndarray,
    goals: dict[str, np.ndarray],
    *,
    params: AttractorParams | None = None,
    orientation: Orientation = "full",
    period: float = DEFAULT_PERIOD,
    checker: CollisionChecker | None = None,
    seed: int = 0,
    models: tuple[str, ...] = MODELS,
    timing: TimeScaling | None = None,
) -> dict[str, ModelRun]:
    """Plan ``q0`` → ``goals`` with each model; results keyed ``improved``, ``attractor``, ``rrt``.

    Both attractors are timed by ``timing`` (None: the calibration file's ``[motion]``); RRT's
    straight segments are always timed at the full limits (``plan_joint_move``): the
    limit-timed reference."""
    params = params or AttractorParams()
    runs: dict[str, ModelRun] = {}
    if "improved" in models:
        runs["improved"] = _attractor_run("improved", robot, q0, goals, params, orientation, period, timing)
    if "attractor" in models:
        plain = replace(params, constraint="none")
        runs["attractor"] = _attractor_run("attractor", robot, q0, goals, plain, orientation, period, timing)
    if "rrt" in models:
        t = time.perf_counter()
        try:
            rrt = plan_rrt(robot, q0, goals, checker=checker, orientation=orientation, period=period, seed=seed)
        except PlanningError as exc:  # no IK solution, start or goal in collision: a failed row, not a crash
            runs["rrt"] = ModelRun("rrt", False, str(exc), None, time.perf_counter() - t, 0.0, None, None)
            return runs
        m = None
        if rrt.success and rrt.trajectory is not None:
            m = trajectory_metrics(
                rrt.trajectory,
                robot,
                goals,
                planning_time=rrt.planning_time,
                position_tolerance=params.position_tolerance,
                rotation_tolerance=params.rotation_tolerance,
                orientation=orientation,
            )
        runs["rrt"] = ModelRun("rrt", rrt.success, rrt.reason, rrt.trajectory, rrt.planning_time, 0.0, m, rrt)
    return runs
