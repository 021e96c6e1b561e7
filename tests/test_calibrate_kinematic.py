"""Kinematic calibration: the fit recovers known perturbations from noisy synthetic data,
explains the measurements to the noise level, and refuses data that cannot identify it."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from drma_hw.calibrate.errors import CalibrationError, DegenerateDataError
from drma_hw.calibrate.kinematic import _Model, calibrate_kinematics, kinematic_parameters, tool_positions
from drma_hw.calibrate.measurements import MeasurementSet
from drma_hw.calibrate.synthetic import KinematicErrors, random_errors, synthesize
from drma_hw.calibrate.writer import render_update
from drma_hw.description import DEFAULT_DESCRIPTION, homogeneous, load_description, parse_description, rpy_matrix

NOISE = 0.5e-3  # m per coordinate, the must-show noise level


@pytest.fixture(scope="module")
def desc():
    return load_description()


def _truth(desc, seed: int) -> KinematicErrors:
    """Random offsets (σ 0.5°) and D-H length errors (σ 1 mm), without the two a's that no
    position measurement separates from the wrist offsets (tested separately)."""
    errors = random_errors(desc, np.random.default_rng(seed))
    lengths = {j: dict(v) for j, v in errors.lengths.items()}
    for j in ("left_7", "right_7"):
        lengths[j]["a"] = 0.0
    return KinematicErrors(errors.offsets, lengths)


def _true_value(errors: KinematicErrors, fp) -> float:
    par = fp.parameter
    if par.kind == "offset":
        return errors.offsets[par.joint]
    return errors.lengths[par.joint][par.kind]


def test_jacobian_matches_finite_differences_of_a_perturbed_description(desc):
    """The analytic Jacobian against pinocchio FK of descriptions rebuilt from an edited TOML dict."""
    raw = tomllib.loads(DEFAULT_DESCRIPTION.read_text())
    rng = np.random.default_rng(3)
    sides = ("left", "right", "left", "right")
    q = rng.uniform(desc.lower, desc.upper, size=(len(sides), desc.n_joints))
    params = kinematic_parameters(desc, ("left", "right"), dh=True)
    J = _Model(desc, params, sides, q, np.zeros((len(sides), 3)), None).jacobian(np.zeros(len(params)))
    h = 1e-6
    for k, par in enumerate(params):
        if par.kind == "offset":
            dq = np.zeros(desc.n_joints)
            dq[desc.index(par.joint)] = h
            fd = (tool_positions(desc, sides, q + dq) - tool_positions(desc, sides, q - dq)) / (2 * h)
        else:
            pos = []
            for step in (h, -h):
                edited = tomllib.loads(DEFAULT_DESCRIPTION.read_text())
                for arm in edited["arms"].values():
                    for row in arm["dh"]:
                        if row["joint"] == par.joint:
                            row[par.kind] += step
                pos.append(tool_positions(parse_description(edited), sides, q))
            fd = (pos[0] - pos[1]) / (2 * h)
        np.testing.assert_allclose(J[:, k], fd.ravel(), atol=1e-6, err_msg=par.name)
    assert raw == tomllib.loads(DEFAULT_DESCRIPTION.read_text())  # nothing edited on disk


def test_recovers_offsets_and_lengths_within_tolerance_at_the_noise_level(desc):
    errors = _truth(desc, seed=11)
    data = synthesize(desc, errors, np.random.default_rng(12), n_per_side=100, noise=NOISE)
    result = calibrate_kinematics(desc, data, dh=True)

    assert len(result.parameters) == 13 + 26  # 15 offsets + 28 lengths − 4 never identifiable
    for fp in result.parameters:
        err = fp.correction - _true_value(errors, fp)
        # stated tolerances: within 4σ of the truth, σ below 2 mrad (offsets) / 0.2 mm (lengths)
        assert abs(err) < 4 * fp.std, (fp.name, err, fp.std)
        assert fp.std < (2e-3 if fp.parameter.kind == "offset" else 0.2e-3), fp.name
    # residuals at the noise level: σ̂ unbiased, the RMS smaller by the fitted degrees of freedom
    assert result.noise_estimate == pytest.approx(NOISE, rel=0.1)
    m, n = 3 * len(data), len(result.parameters)
    assert result.rms_after == pytest.approx(NOISE * math.sqrt(1 - n / m), rel=0.1)
    assert result.rms_before > 4 * result.rms_after
    assert not result.warnings


def test_names_what_no_position_measurement_identifies(desc):
    data = synthesize(desc, _truth(desc, 5), np.random.default_rng(6), n_per_side=40, noise=NOISE)
    result = calibrate_kinematics(desc, data, dh=True)
    # The tip lies on the last joint's axis; the wrist a is a rotation of the joint before it.
    assert set(result.held) == {"offset.left_7", "offset.right_7", "a.left_7", "a.right_7"}
    assert "moves no measured point" in result.held["offset.left_7"]
    assert "offset.left_6" in result.held["a.left_7"]


def test_calibrated_file_explains_the_measurements(desc, tmp_path):
    """End to end: the new file's zero offsets turn the same encoder counts into angles whose FK
    (with the new D-H lengths) matches the measured positions to the noise level."""
    errors = _truth(desc, seed=21)
    data = synthesize(desc, errors, np.random.default_rng(22), n_per_side=80, noise=NOISE)
    result = calibrate_kinematics(desc, data, dh=True)
    new = render_update(desc.path, result.update("test")).description
    counts = np.array([[j.can.rad_to_counts(v) for j, v in zip(desc.joints, q)] for q in data.q])
    q_new = np.array([[j.can.counts_to_rad(int(c)) for j, c in zip(new.joints, row)] for row in counts])
    before = np.sqrt(np.mean((tool_positions(desc, data.sides, data.q) - data.p) ** 2))
    after = np.sqrt(np.mean((tool_positions(new, data.sides, q_new) - data.p) ** 2))
    assert after < 1.1 * NOISE < before / 4


def test_fits_an_unknown_device_frame(desc):
    T = homogeneous(rpy_matrix((0.05, -0.1, 2.2)), np.array([2.5, -1.2, 0.4]))
    data = synthesize(desc, _truth(desc, 31), np.random.default_rng(32), n_per_side=60, noise=NOISE, device_frame=T)
    with_frame = calibrate_kinematics(desc, data, dh=True, fit_frame=True)
    assert with_frame.noise_estimate == pytest.approx(NOISE, rel=0.15)
    assert "frame." in with_frame.held["offset.torso"]  # torso yaw is a device-frame yaw
    assert np.linalg.norm(with_frame.frame[:3, 3] - T[:3, 3]) < 0.05


def test_all_samples_at_one_pose_is_refused(desc):
    data = synthesize(desc, _truth(desc, 1), np.random.default_rng(2), n_per_side=1, sides=("left",))
    one_pose = MeasurementSet(("left",) * 30, np.repeat(data.q, 30, axis=0), np.repeat(data.p, 30, axis=0), source="poses.csv")
    with pytest.raises(DegenerateDataError, match=r"all 30 samples in poses.csv were taken at one pose"):
        calibrate_kinematics(desc, one_pose)


def test_too_few_poses_names_the_parameters_they_cannot_identify(desc):
    data = synthesize(desc, _truth(desc, 1), np.random.default_rng(2), n_per_side=4, sides=("left",))
    with pytest.raises(DegenerateDataError, match=r"cannot identify \d+ of \d+ parameters: .*d\.left_\d") as exc:
        calibrate_kinematics(desc, data, dh=True)
    assert "--fix" in str(exc.value)
    # with the lengths held, the same four poses do give the seven offsets
    result = calibrate_kinematics(desc, data, dh=True, fix=("a.*", "d.*"))
    assert {fp.parameter.kind for fp in result.parameters} == {"offset"}


def test_one_arm_data_fits_only_that_arm(desc):
    data = synthesize(desc, _truth(desc, 8), np.random.default_rng(9), n_per_side=30, sides=("right",))
    result = calibrate_kinematics(desc, data)
    assert {fp.parameter.joint for fp in result.parameters} == {"torso", *(f"right_{i}" for i in range(1, 7))}


def test_unknown_fix_pattern_is_an_error(desc):
    data = synthesize(desc, _truth(desc, 8), np.random.default_rng(9), n_per_side=10, sides=("left",))
    with pytest.raises(CalibrationError, match="matches no parameter"):
        calibrate_kinematics(desc, data, fix=("offset.elbow",))


def test_offsets_become_zero_offset_counts(desc):
    data = synthesize(desc, KinematicErrors({"left_2": 0.01}), np.random.default_rng(4), n_per_side=30, noise=1e-6, sides=("left",))
    update = calibrate_kinematics(desc, data).update()
    can = desc.joint("left_2").can
    # true angle = reading + 0.01 rad ⇒ the count at q = 0 moves by −sign·0.01·counts/rad
    assert update.zero_offsets["left_2"] == pytest.approx(can.zero_offset - can.sign * 0.01 * can.counts_per_rad, abs=2)
    assert all(abs(z - desc.joint(j).can.zero_offset) < 50 for j, z in update.zero_offsets.items() if j != "left_2")


def test_holding_everything_identifiable_leaves_nothing_to_fit(desc):
    data = synthesize(desc, _truth(desc, 8), np.random.default_rng(9), n_per_side=10, sides=("left",))
    with pytest.raises(CalibrationError, match="nothing left to fit"):
        calibrate_kinematics(desc, data, fix=("offset.left_[1-6]", "offset.torso"))  # offset.left_7 moves no point
