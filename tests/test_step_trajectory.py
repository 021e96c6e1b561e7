"""What is checked is what runs: one builder makes a step's stream, the validator checks it
densely, the executor streams it sample for sample; operator motions are collision-checked;
a part lost during a carry fails the step. (``twin_env``: tests/conftest.py.)"""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings, strategies as st

from drma_agents.execution import REBASE_S
from drma_agents.skills import Action, Skill, StepPlan
from drma_agents.validation import SceneKinematics, attractor_motion_check
from drma_hw.collision import CollisionChecker, CollisionReport
from drma_hw.motion.clearance import SweptDistance, first_collision
from drma_hw.motion.operator import CollisionError, checked_joint_move

PERIOD = 0.004
# Found by search: the straight joint line from here to home sweeps left_link_4 through the table.
THROUGH_TABLE = [-0.609, 2.357, 0.917, 0.458, 0.835, 1.64, -1.698]


def _validated(env, be, plan):
    verdict = env.safety.validate_plan(plan, env.state_now(), be.read().q.copy())
    assert verdict.ok, verdict.failure
    assert verdict.keyframes.motion is not None
    return verdict.keyframes


def test_the_executed_setpoints_are_the_checked_trajectory_sample_by_sample(twin_env) -> None:
    env, be, _ = twin_env
    kf = _validated(env, be, StepPlan(Action(Skill.GRASP, "bottle_1"), Action(Skill.WAIT)))
    assert env.execute(StepPlan(Action(Skill.GRASP, "bottle_1"), Action(Skill.WAIT)), kf).ok
    assert env.checked[0] is kf.motion
    checked = [seg.trajectory for m in env.checked for seg in m.trajectory.segments]
    k = 0
    blend = int(round(REBASE_S / PERIOD))
    for rec in env.motions:
        ticks = rec.result.stats.ticks
        setpoints = np.array([s[2] for s in env.samples[k : k + ticks]])
        k += ticks
        assert any(rec.trajectory is t for t in checked), f"{rec.label} was not a checked segment"
        traj = rec.trajectory
        n = len(traj)
        assert rec.result.clamped_ticks == 0
        dev = np.abs(setpoints[:n] - traj.q).max(axis=1)
        # Only the start is blended onto the measured position (a gap the check allows), and
        # only for REBASE_S; then the stream is the checked samples exactly; the loop's settle
        # ticks repeat the last one. (1e-12: the supervisor's q + ((q_want − q)/dt)·dt rounding.)
        assert dev[blend:].max(initial=0.0) <= 1e-12
        assert dev[:blend].max(initial=0.0) <= np.abs(setpoints[0] - traj.q[0]).max() + 1e-12
        np.testing.assert_allclose(setpoints[n:], np.repeat(traj.q[-1:], ticks - n, axis=0), atol=1e-12, rtol=0)
    assert k == len(env.samples)
    # the grasp's descent, dwell and lift all ran
    assert [r.label.split(" while")[0] for r in env.motions][:3] == ["left_arm above bottle_1", "left_arm at bottle_1 (grasp)", "left_arm at bottle_1 (grasp)"]


def test_an_idle_arm_at_home_keeps_its_joints_in_the_checked_stream(desc, robot) -> None:
    from drma_agents.world import initial_state
    from drma_sim.scenes import build_scene

    layout = build_scene("bottles-1", desc, 0).layout
    kin = SceneKinematics(desc, layout, motion_check=attractor_motion_check)
    kf, fail = kin.keyframes(layout, initial_state(layout), StepPlan(Action(Skill.GRASP, "bottle_1"), Action(Skill.WAIT)), desc.home.copy())
    assert fail is None, fail
    q = kf.motion.trajectory.stream().q
    ri = desc.arm_indices("right")
    torso = desc.index(desc.torso_joint)
    assert np.ptp(q[:, torso]) > 1e-3  # the attractor turns the torso...
    np.testing.assert_array_equal(q[:, ri], np.repeat(desc.home[None, ri], len(q), axis=0))  # ...the right arm stays at home


def test_the_way_home_is_checked_along_the_executed_joint_line(desc, robot) -> None:
    from drma_agents.search import fewest_steps
    from drma_agents.skills import apply_step
    from drma_agents.world import initial_state
    from drma_sim.scenes import build_scene

    layout = build_scene("bottles-1", desc, 0).layout
    kin = SceneKinematics(desc, layout, motion_check=attractor_motion_check)
    state, q = initial_state(layout), desc.home.copy()
    step = fewest_steps(layout).plan[0]  # both arms grasp
    kf, fail = kin.keyframes(layout, state, step, q)
    assert fail is None, fail
    state, q = apply_step(layout, state, step), kf.q_final
    seen: list[np.ndarray] = []
    original = kin.checker.check
    kin.checker.check = lambda qq, ignore=(): (seen.append(np.array(qq)), original(qq, ignore))[1]
    kf, fail = kin.keyframes(layout, state, StepPlan(Action(Skill.RESET), Action(Skill.RESET)), q)
    assert fail is None, fail
    stream = kf.motion.trajectory.stream().q
    d = desc.home - q
    for qq in stream:  # every executed sample lies on the straight line home
        s = float(np.dot(qq - q, d) / np.dot(d, d))
        np.testing.assert_allclose(qq, q + s * d, atol=1e-9)
    np.testing.assert_allclose(stream[-1], desc.home)
    # checked densely: between two checked configurations no pair closes by more than the spacing
    sweep = SweptDistance(robot)
    gaps = [sweep.between(np.stack([a, b]))[0] for a, b in zip(seen, seen[1:])]
    assert len(seen) > 5 and max(gaps) <= kin.spacing + 1e-12


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 10_000))
def test_the_lever_arm_bound_covers_every_body_point(robot, seed: int) -> None:
    desc = robot.description
    rng = np.random.default_rng(seed)
    q0 = rng.uniform(desc.lower, desc.upper)
    q1 = np.clip(q0 + rng.normal(0.0, 0.02, robot.nq), desc.lower, desc.upper)
    bound = SweptDistance(robot).between(np.stack([q0, q1]))[0] / 2  # per body (the 2 is for pairs)
    data = robot.create_data()
    moved = 0.0
    pts = {}
    for qq in (q0, q1):
        pin.forwardKinematics(robot.model, data, qq)
        pin.updateFramePlacements(robot.model, data)
        for link in robot.links:
            if link.capsule is None:
                continue
            M = data.oMf[robot.model.getFrameId(link.name)]
            for k, p in enumerate((link.capsule.start, link.capsule.end)):
                pts.setdefault((link.name, k), []).append(M.act(np.asarray(p, float)))
    for a, b in pts.values():
        moved = max(moved, float(np.linalg.norm(b - a)))
    assert moved <= bound + 1e-12


def test_first_collision_checks_inside_a_tick_that_moves_further_than_the_spacing(robot) -> None:
    q = np.stack([robot.description.home, robot.description.home])
    q[1, 1] += 0.05  # left_1 turns 0.05 rad in one sample: tens of mm at the hand
    seen = []
    free = CollisionReport((), 1.0, ("", ""), ())
    res = first_collision(q, lambda qq: (seen.append(qq), free)[1], SweptDistance(robot), 0.004)
    assert res.free and len(seen) > 3
    sweep = SweptDistance(robot)
    assert max(sweep.between(np.stack([a, b]))[0] for a, b in zip(seen, seen[1:])) <= 0.004 + 1e-12


def test_home_through_the_table_is_refused_naming_the_pair_or_planned_around(desc, robot) -> None:
    q0 = desc.home.copy()
    q0[desc.arm_indices("left")] = THROUGH_TABLE
    with pytest.raises(CollisionError, match="left_link_4–table") as exc:
        checked_joint_move(robot, q0, desc.home, around=False, label="home")
    assert ("left_link_4", "table") in exc.value.pairs
    traj = checked_joint_move(robot, q0, desc.home, label="home", rrt_budget=10.0)
    assert traj.meta.get("planner") == "rrt-connect"
    np.testing.assert_allclose(traj.q[-1], desc.home)
    assert first_collision(traj.q, CollisionChecker(robot, margin=0.005).check, SweptDistance(robot), 0.004).free


def test_move_into_the_table_is_refused_before_anything_moves(capsys, desc, robot) -> None:
    from drma_hw.cli import main
    from drma_hw.motion import plan_joint_move

    q0 = desc.home.copy()
    q0[desc.arm_indices("left")] = THROUGH_TABLE
    hit = first_collision(plan_joint_move(desc, q0, desc.home).q, CollisionChecker(robot, margin=0.005).check, SweptDistance(robot), 0.004)
    assert not hit.free  # a configuration with the elbow in the table top
    code = main(["move", "--to", "q=" + ",".join(f"{v:.6f}" for v in hit.q), "--backend", "mujoco"])
    err = capsys.readouterr().err
    assert code != 0 and "left_link_4–table" in err and "nothing was moved" in err


def test_a_part_dropped_during_the_carry_fails_the_step_with_the_reason(twin_env) -> None:
    import mujoco

    env, be, events = twin_env
    grasp = StepPlan(Action(Skill.GRASP, "bottle_1"), Action(Skill.WAIT))
    assert env.execute(grasp, _validated(env, be, grasp)).ok
    assert be.read().vacuum_ok["left"]
    carry = StepPlan(Action(Skill.MOVE_TO, "left_tray"), Action(Skill.WAIT))
    kf = _validated(env, be, carry)
    tw = be.twin

    def drop(kind: str, fields: dict) -> None:
        events.append((kind, fields))
        if kind == "motion" and tw.suction.held()["left"] is not None:
            # the bottle slips off the cup mid-carry: weld gone, bottle a few cm below and aside
            cup = tw.suction.cups["left"]
            tw.suction._release(tw.data, cup)
            bid = mujoco.mj_name2id(tw.model, mujoco.mjtObj.mjOBJ_BODY, "bottle_1")
            adr = tw.model.jnt_qposadr[tw.model.body_jntadr[bid]]
            tw.data.qpos[adr : adr + 3] += (0.0, 0.15, -0.05)
            mujoco.mj_forward(tw.model, tw.data)

    env.progress = drop
    out = env.execute(carry, kf)
    assert not out.ok and "left suction cup lost bottle_1 during left_arm above left_tray" in out.reason
    assert be.read().suction_command["left"] is False  # valve closed
    assert env.observe().holding["left"] is None


def test_a_start_off_the_checked_one_is_re_planned_and_re_checked_not_run_unchecked(twin_env) -> None:
    from drma_hw.motion import plan_joint_move

    env, be, _ = twin_env
    plan = StepPlan(Action(Skill.GRASP, "bottle_1"), Action(Skill.WAIT))
    kf = _validated(env, be, plan)
    # after validation someone nudges the torso 0.02 rad: ~30 mm at the hands, far over the allowance
    q0 = be.read().q.copy()
    q1 = q0.copy()
    q1[0] += 0.02
    assert env.loop.execute(plan_joint_move(env.desc, q0, q1, PERIOD)).ok
    assert kf.motion.gap(kf.motion.trajectory.q_start, be.read().q) > kf.motion.allowance
    calls = []
    original = kf.motion._recheck
    kf.motion._recheck = lambda q, k: (calls.append((q.copy(), k)), original(q, k))[1]
    assert env.execute(plan, kf).ok
    assert calls and calls[0][1] == 0  # the whole step, from phase 0
    assert abs(calls[0][0][0] - q1[0]) < 5e-3  # re-planned from where the torso was measured (it settles near q1)
    first = env.motions[0]  # (the nudge ran on the loop directly, not through the environment)
    assert first.trajectory is env.checked[1].trajectory.segments[0].trajectory  # the re-checked stream ran
    assert env.replans >= 1
