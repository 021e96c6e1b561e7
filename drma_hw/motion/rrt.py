"""RRT-Connect baseline (paper §3.4, Figure 10a): joint-space sampling planner + time parametrisation.

OMPL (PyPI ``ompl``, nanobind bindings) plans in the 15-D joint space with
:class:`~drma_hw.collision.CollisionChecker` as the state validity check; its path is
shortcut by OMPL's simplifier and then timed segment by segment with ruckig
(:func:`~drma_hw.motion.limits.plan_joint_move`: rest to rest, phase-synchronised, so each
timed segment is exactly the straight joint-space segment OMPL validated).

The joint space is normalised to [0, 1] per joint range before OMPL sees it, so the sampling
metric does not favour the joints with wide ranges; the segment checking resolution is set
so that no joint moves more than ``resolution`` rad between two checked states.

Cartesian goals are turned into a joint goal by IK (one arm after the other, torso locked
at its start angle, seeded from the start configuration).
"""

from __future__ import annotations

import gc
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from ..collision import CollisionChecker
from ..description import SIDES
from ..errors import PlanningError
from ..kinematics import OrientationMode, RobotModel, solve_ik
from ..trajectory import JointTrajectory
from .limits import DEFAULT_PERIOD, plan_joint_move

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RRTPlan:
    """Outcome of :func:`plan_rrt`. ``trajectory`` is None unless ``success``."""

    success: bool
    reason: str
    path: np.ndarray = field(repr=False)  # K×nq waypoints (rad), start and goal included; empty on failure
    trajectory: JointTrajectory | None = field(repr=False)
    q_goal: np.ndarray | None = field(repr=False)
    planning_time: float  # s, wall clock: IK + search + simplification + timing
    search_time: float  # s, of which OMPL's search and simplification
    collision_checks: int

    def __bool__(self) -> bool:
        return self.success


def goal_configuration(
    robot: RobotModel,
    q0: np.ndarray,
    goals: dict[str, np.ndarray],
    *,
    orientation: OrientationMode = "full",
    seed: int = 0,
) -> np.ndarray:
    """A joint configuration that puts each tool on its goal (IK per arm, torso kept).

    Raises :class:`PlanningError` naming the arm whose goal IK cannot reach.
    """
    data = robot.create_data()
    q = np.array(q0, dtype=float)
    rng = np.random.default_rng(seed)
    for side in SIDES:
        if side not in goals:
            continue
        res = solve_ik(robot, data, side, goals[side], q, orientation=orientation, lock_torso=True, rng=rng)
        if not res.success:
            raise PlanningError(
                f"no IK solution for the {side} arm goal (best: {res.position_error * 1000:.1f} mm, {math.degrees(res.rotation_error):.2f}° off)"
            )
        q = res.q
    return q


def plan_rrt(
    robot: RobotModel,
    q0: np.ndarray,
    goals: dict[str, np.ndarray] | None = None,
    *,
    q_goal: np.ndarray | None = None,
    checker: CollisionChecker | None = None,
    orientation: OrientationMode = "full",
    period: float = DEFAULT_PERIOD,
    time_budget: float = 5.0,
    resolution: float = 0.02,
    seed: int = 0,
    simplify: bool = True,
) -> RRTPlan:
    """RRT-Connect from ``q0`` to ``q_goal`` (or to the IK solution of ``goals``), collision
    checked with ``checker`` (default: the robot in its bare work cell), then timed.

    Returns an :class:`RRTPlan`; ``success`` is False with a ``reason`` when no path was found
    within ``time_budget`` seconds of search. OMPL's random generator is process-global and
    accepts a seed only before its first use: ``seed`` makes the first plan of a process
    reproducible, later plans continue the same random sequence.
    """
    from ompl import base as ob, geometric as og, util as ou

    t0 = time.perf_counter()
    desc = robot.description
    nq = robot.nq
    lo, hi = desc.lower, desc.upper
    span = hi - lo
    q_start = np.asarray(q0, dtype=float)
    if q_start.shape != (nq,) or not np.all(np.isfinite(q_start)) or not desc.within_limits(q_start, 1e-9):
        raise PlanningError(f"start configuration must be {nq} finite joint angles inside the limits")
    if q_goal is None:
        if not goals:
            raise PlanningError("plan_rrt needs goal poses or a goal configuration")
        q_goal = goal_configuration(robot, q_start, goals, orientation=orientation, seed=seed)
    q_goal = np.asarray(q_goal, dtype=float)
    if q_goal.shape != (nq,) or not np.all(np.isfinite(q_goal)) or not desc.within_limits(q_goal, 1e-9):
        raise PlanningError(f"goal configuration must be {nq} finite joint angles inside the limits")
    checker = checker or CollisionChecker(robot)
    for name, q in (("start", q_start), ("goal", q_goal)):
        report = checker.check(q)
        if not report.collision_free:
            raise PlanningError(f"the {name} configuration is in collision: {report.describe()}")

    checks = [0]
    faults: list[BaseException] = []

    def valid(state) -> bool:
        if faults:
            return False
        try:
            checks[0] += 1
            q = lo + span * np.array(state[0:nq])
            return checker.check(q).collision_free
        except Exception as exc:  # noqa: BLE001 — an exception must not unwind through OMPL's C++ frames
            faults.append(exc)
            return False

    ou.setLogLevel(ou.LogLevel.LOG_WARN)
    space = ob.RealVectorStateSpace(nq)
    bounds = ob.RealVectorBounds(nq)
    bounds.setLow(0.0)
    bounds.setHigh(1.0)
    space.setBounds(bounds)
    # Longest unchecked step, as a fraction of the space extent √nq: ≤ resolution rad per joint.
    space.setLongestValidSegmentFraction(min(0.05, resolution / float(span.max()) / math.sqrt(nq)))
    ss = og.SimpleSetup(space)
    ss.setStateValidityChecker(valid)
    a, b = space.allocState(), space.allocState()
    for i in range(nq):
        a[i] = float((q_start[i] - lo[i]) / span[i])
        b[i] = float((q_goal[i] - lo[i]) / span[i])
    ss.setStartAndGoalStates(a, b, 1e-9)
    # OMPL's generator is process-global and takes a seed only before its first use; later
    # calls would log an error and keep the running sequence, so they are made silently.
    ou.setLogLevel(ou.LogLevel.LOG_NONE)
    ou.RNG.setSeed(int(seed) + 1)  # OMPL treats seed 0 as "pick one"
    ou.setLogLevel(ou.LogLevel.LOG_WARN)
    planner = og.RRTConnect(ss.getSpaceInformation())
    ss.setPlanner(planner)
    try:
        t_search = time.perf_counter()
        solved = ss.solve(float(time_budget))
        if faults:
            raise PlanningError(f"collision check failed during RRT search: {faults[0]}") from faults[0]
        if not solved or not ss.haveExactSolutionPath():
            return RRTPlan(
                False,
                f"RRT-Connect found no path within {time_budget:g} s ({checks[0]} collision checks)",
                np.empty((0, nq)),
                None,
                q_goal,
                time.perf_counter() - t0,
                time.perf_counter() - t_search,
                checks[0],
            )
        if simplify:
            ss.simplifySolution()
        raw = ss.getSolutionPath()
        path = np.array([lo + span * np.array(raw.getState(k)[0:nq]) for k in range(raw.getStateCount())])
        search_time = time.perf_counter() - t_search
    finally:
        # Drop every OMPL object before returning: nanobind reports them as leaks at exit otherwise.
        del ss, planner, space, bounds, a, b
        gc.collect()
    path[0], path[-1] = q_start, q_goal
    path = np.clip(path, lo, hi)
    parts = [plan_joint_move(desc, path[i], path[i + 1], period) for i in range(len(path) - 1)]
    # Each segment starts where the previous one ended: drop the repeated sample.
    qs = np.concatenate([parts[0].q] + [p.q[1:] for p in parts[1:]])
    dqs = np.concatenate([parts[0].dq] + [p.dq[1:] for p in parts[1:]])  # type: ignore[index]  # plan_joint_move always sets dq
    traj = JointTrajectory(period, qs, dqs, None, "rrt", {"waypoints": len(path)})
    return RRTPlan(True, f"path with {len(path)} waypoints", path, traj, q_goal, time.perf_counter() - t0, search_time, checks[0])
