"""Joint calibration workflow: drives whose true zero offsets and direction signs differ from
the file are recovered from readings at the marks; unsafe or inconsistent results are refused.

The hardware here is a minimal stand-in for the two interfaces the workflow talks to (a
joint held at angle q reads ``zero + sign·k·q`` counts); the same workflow against the
emulated CiA 402 drives on the virtual bus is in tests/test_calibrate_vcan.py.
"""

from __future__ import annotations

import math
import shutil
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from drma_hw.calibrate.errors import CalibrationError, UnsafeCalibrationError
from drma_hw.calibrate.joints import Target, calibrate_joints, load_references
from drma_hw.calibrate.writer import render_update
from drma_hw.description import DEFAULT_DESCRIPTION, load_description


class HeldJoints:
    """Encoders of joints a person holds: true mapping counts = zero + sign·k·q, plus read noise."""

    def __init__(self, desc, zero: dict[str, int], sign: dict[str, int], rng, noise_counts: int = 5) -> None:
        self.desc, self.zero, self.sign, self.rng, self.noise = desc, zero, sign, rng, noise_counts
        self.q = {j: float(h) for j, h in zip(desc.joint_names, desc.home)}
        self.wobble = 0.0  # rad of motion during a recording (a hand that does not hold still)

    def read_counts(self, joint: str) -> int:
        k = self.desc.joint(joint).can.counts_per_rad
        q = self.q[joint] + self.rng.uniform(-self.wobble, self.wobble)
        return int(round(self.zero[joint] + self.sign[joint] * k * q + self.rng.integers(-self.noise, self.noise + 1)))


class Hands:
    """The operator: puts the joint at the mark (within ``placement`` rad) or at a hard stop."""

    def __init__(self, joints: HeldJoints, stops: dict[str, tuple[float, float]], rng, placement: float = 2e-5) -> None:
        self.joints, self.stops, self.rng, self.placement = joints, stops, rng, placement
        self.seen: list[Target] = []

    def place(self, target: Target) -> None:
        self.seen.append(target)
        lo, hi = self.stops[target.joint]
        q = {"mark": target.q, "lower_stop": lo, "upper_stop": hi}[target.kind]
        self.joints.q[target.joint] = q + self.rng.uniform(-self.placement, self.placement)


@pytest.fixture(scope="module")
def desc():
    return load_description()


def _robot(desc, seed: int, flip=("left_2", "right_5", "torso")):
    """True zero offsets up to ±0.05 rad away from the file and some signs flipped."""
    rng = np.random.default_rng(seed)
    zero = {j.name: j.can.zero_offset + int(rng.uniform(-0.05, 0.05) * j.can.counts_per_rad) for j in desc.joints}
    sign = {j.name: -j.can.sign if j.name in flip else j.can.sign for j in desc.joints}
    stops = {j.name: (j.lower - 0.05, j.upper + 0.05) for j in desc.joints}
    joints = HeldJoints(desc, zero, sign, rng)
    return joints, Hands(joints, stops, rng)


def test_recovers_random_offsets_and_flipped_signs(desc):
    joints, hands = _robot(desc, seed=1)
    result = calibrate_joints(desc, load_references(desc), joints, hands)
    for j in desc.joints:
        fit = result.fits[j.name]
        assert fit.sign == joints.sign[j.name], j.name
        assert abs(fit.zero_offset - joints.zero[j.name]) < j.can.gear_ratio, j.name  # < one count × gear ratio
    assert {w.split(":")[0] for w in result.warnings if "flips" in w} == {"left_2", "right_5", "torso"}
    # the new file carries the true mapping: a joint at q reads q again
    new = render_update(DEFAULT_DESCRIPTION, result.update("test")).description
    for j in new.joints:
        counts = joints.zero[j.name] + joints.sign[j.name] * j.can.counts_per_rad * 0.3
        assert j.can.counts_to_rad(int(round(counts))) == pytest.approx(0.3, abs=1e-4)


def test_asks_for_every_mark_then_both_stops(desc):
    joints, hands = _robot(desc, seed=2)
    calibrate_joints(desc, load_references(desc), joints, hands, joints=("left_4",))
    kinds = [(t.kind, t.q) for t in hands.seen]
    assert kinds == [
        ("mark", pytest.approx(math.pi / 6)),
        ("mark", pytest.approx(math.pi / 2)),
        ("mark", pytest.approx(math.pi)),
        ("lower_stop", None),
        ("upper_stop", None),
    ]
    assert "hard stop" in hands.seen[-1].describe() and "[5/5]" in hands.seen[-1].describe()


def test_refuses_limits_beyond_the_hard_stops(desc):
    joints, hands = _robot(desc, seed=3)
    spec = desc.joint("left_3")
    hands.stops["left_3"] = (spec.lower + 0.1, spec.upper + 0.05)  # travel shorter than the soft range
    with pytest.raises(UnsafeCalibrationError, match=r"left_3: .*lower limit -1.0290 rad is not 0.02 rad inside the hard stop"):
        calibrate_joints(desc, load_references(desc), joints, hands, joints=("left_3",))


def test_refuses_a_home_pose_outside_the_travel(desc, tmp_path):
    # a robot whose file limits are wide but whose joint cannot reach home
    joints, hands = _robot(desc, seed=4)
    home = desc.home[desc.index("left_1")]
    hands.stops["left_1"] = (-0.8, home - 0.3)
    with pytest.raises(UnsafeCalibrationError, match="home pose"):
        calibrate_joints(desc, load_references(desc), joints, hands, joints=("left_1",))


def test_refuses_a_joint_that_was_not_at_its_mark(desc):
    joints, hands = _robot(desc, seed=5)
    place = hands.place

    def sloppy(target):
        place(target)
        if target.kind == "mark" and target.index == 2:
            joints.q[target.joint] += 0.05  # 3° off the mark

    hands.place = sloppy
    with pytest.raises(CalibrationError, match=r"torso: the reading at mark .* off the line"):
        calibrate_joints(desc, load_references(desc), joints, hands, joints=("torso",))


def test_refuses_a_wrong_gear_ratio(desc):
    joints, hands = _robot(desc, seed=6)
    wrong = replace(desc, joints=tuple(replace(j, can=replace(j.can, gear_ratio=j.can.gear_ratio * 1.1)) if j.name == "left_6" else j for j in desc.joints))
    with pytest.raises(CalibrationError, match="left_6: the marks give .* counts/rad, the file"):
        calibrate_joints(wrong, load_references(desc), joints, hands, joints=("left_6",))


def test_refuses_a_joint_moving_while_recording(desc):
    joints, hands = _robot(desc, seed=7)
    joints.wobble = 0.01
    with pytest.raises(CalibrationError, match="moved while recording"):
        calibrate_joints(desc, load_references(desc), joints, hands, joints=("right_1",))


@pytest.mark.parametrize(
    ("edit", "match"),
    [
        (lambda t: t.replace("left_3 = [0.0, 1.5707963267948966, 3.141592653589793]", "left_3 = [0.0]"), "marks.left_3: needs at least two"),
        (lambda t: t.replace("torso = [-0.5, 0.0, 0.5]", "torso = [-2.0, 0.0, 0.5]"), "mark -2.0 rad is outside the joint limits"),
        (lambda t: t.replace("right_7 = ", "elbow = [0.0, 1.0]\nright_7 = "), "marks.elbow: no such joint"),
        (lambda t: t.replace("reads = 20", "reeds = 20"), "reeds: unknown key"),
    ],
)
def test_reference_file_errors_name_the_key(desc, tmp_path, edit, match):
    path = tmp_path / "refs.toml"
    shutil.copy(DEFAULT_DESCRIPTION.with_name("joint_references.toml"), path)
    path.write_text(edit(path.read_text()))
    with pytest.raises(CalibrationError, match=match):
        load_references(desc, path)


@settings(max_examples=40, deadline=None)
@given(
    joint=st.sampled_from([j.name for j in load_description().joints]),
    sign=st.sampled_from([1, -1]),
    zero=st.integers(-(2**30), 2**30),
    marks=st.lists(st.floats(0.0, 1.0), min_size=2, max_size=5),
)
def test_noise_free_marks_give_the_exact_mapping(desc, joint, sign, zero, marks):
    """Whatever the true sign and offset, readings at the marks give them back to the count."""
    spec = desc.joint(joint)
    qs = [spec.lower + m * (spec.upper - spec.lower) for m in marks]
    assume(max(qs) - min(qs) >= 0.2)
    refs = replace(load_references(desc), marks={**load_references(desc).marks, joint: tuple(qs)}, record_stops=False, reads=1)
    joints = HeldJoints(desc, {joint: zero}, {joint: sign}, np.random.default_rng(0), noise_counts=0)
    hands = Hands(joints, {joint: (spec.lower, spec.upper)}, np.random.default_rng(0), placement=0.0)
    fit = calibrate_joints(desc, refs, joints, hands, joints=(joint,)).fits[joint]
    assert (fit.sign, fit.zero_offset) == (sign, zero)


def test_offset_change_uses_the_kinematic_convention(desc):
    """offset_change = true angle − old reading, like the kinematic offsets δ."""
    spec = desc.joint("left_2")
    true_zero = spec.can.zero_offset + int(0.01 * spec.can.counts_per_rad) * spec.can.sign  # old file reads 0.01 rad too high
    joints = HeldJoints(desc, {"left_2": true_zero}, {"left_2": spec.can.sign}, np.random.default_rng(0), noise_counts=0)
    hands = Hands(joints, {"left_2": (spec.lower - 0.05, spec.upper + 0.05)}, np.random.default_rng(0), placement=0.0)
    fit = calibrate_joints(desc, load_references(desc), joints, hands, joints=("left_2",)).fits["left_2"]
    assert fit.offset_change == pytest.approx(-0.01, abs=1e-6)
