"""Synthetic kinematic calibration data: a perturbed robot measured with noise.

The "true" robot is the description with D-H length errors applied (pinocchio FK of that
perturbed description) whose joints read ``q_true − offset`` through the current file. Its
tool tips are measured with isotropic Gaussian noise, optionally in a device frame. Used by
the tests, the docs and ``drma-hw calibrate synthesize`` to rehearse a calibration.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..description import SIDES, RobotDescription
from .kinematic import tool_positions, with_dh_lengths
from .measurements import MeasurementSet


@dataclass(frozen=True)
class KinematicErrors:
    """What is wrong with the file: joint offsets (true angle − reading, rad), D-H length errors (m)."""

    offsets: dict[str, float] = field(default_factory=dict)
    lengths: dict[str, dict[str, float]] = field(default_factory=dict)  # joint -> {"a": Δa, "d": Δd}

    def as_dict(self) -> dict:
        return {"offsets": dict(self.offsets), "lengths": {j: dict(v) for j, v in self.lengths.items()}}


def random_errors(
    desc: RobotDescription,
    rng: np.random.Generator,
    *,
    sides: tuple[str, ...] = SIDES,
    offset_sigma: float = math.radians(0.5),
    length_sigma: float = 1e-3,
    dh: bool = True,
) -> KinematicErrors:
    """Gaussian offset errors on every joint of ``sides`` (torso included) and, with ``dh``,
    Gaussian errors on every D-H a and d of those arms."""
    joints = [desc.torso_joint] + [j for s in SIDES if s in sides for j in desc.arms[s].joints]
    offsets = {j: float(rng.normal(0.0, offset_sigma)) for j in joints}
    lengths: dict[str, dict[str, float]] = {}
    if dh:
        for s in SIDES:
            if s in sides:
                for row in desc.arms[s].dh:
                    lengths[row.joint] = {"a": float(rng.normal(0.0, length_sigma)), "d": float(rng.normal(0.0, length_sigma))}
    return KinematicErrors(offsets, lengths)


def true_description(desc: RobotDescription, errors: KinematicErrors) -> RobotDescription:
    """The geometry of the robot the data comes from (``desc`` with the length errors applied)."""
    rows = {row.joint: row for arm in desc.arms.values() for row in arm.dh}
    lengths = {j: {k: getattr(rows[j], k) + v for k, v in e.items()} for j, e in errors.lengths.items()}
    return with_dh_lengths(desc, lengths)


def synthesize(
    desc: RobotDescription,
    errors: KinematicErrors,
    rng: np.random.Generator,
    *,
    n_per_side: int = 40,
    sides: tuple[str, ...] = SIDES,
    noise: float = 0.5e-3,
    device_frame: np.ndarray | None = None,
    margin: float = 0.05,
) -> MeasurementSet:
    """Measurements of the perturbed robot at random readings inside the limits (``margin``
    rad from them), with Gaussian noise of ``noise`` m per coordinate. With ``device_frame``
    (T_world_device, 4×4) the positions are expressed in that device frame.

    Self-collisions are not checked: the numbers are what matters here, not the path.
    """
    truth = true_description(desc, errors)
    lo, hi = desc.lower + margin, desc.upper - margin
    side_list = tuple(s for s in sides for _ in range(n_per_side))
    q_read = rng.uniform(lo, hi, size=(len(side_list), desc.n_joints))
    delta = np.zeros(desc.n_joints)
    for j, v in errors.offsets.items():
        delta[desc.index(j)] = v
    p = tool_positions(truth, side_list, q_read + delta) + rng.normal(0.0, noise, size=(len(side_list), 3))
    if device_frame is not None:
        R, t = device_frame[:3, :3], device_frame[:3, 3]
        p = (p - t) @ R  # p_device = Rᵀ (p_world − t)
    return MeasurementSet(side_list, q_read, p, source="<synthetic>")
