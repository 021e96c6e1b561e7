"""Rehearse the joint calibration on the virtual bus: emulated drives whose encoder mapping
differs from the file, and simulated hands that hold each joint at its marks and stops.

The emulated drives (:mod:`drma_hw.can.emulator`) are given a *true* description whose
zero offsets and direction signs are perturbed; the calibration reads them through the
file's description and must recover the true mapping.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ..description import RobotDescription
from .joints import Target


def perturbed_encoders(desc: RobotDescription, rng: np.random.Generator, *, max_offset: float = 0.05, flips: int = 3) -> RobotDescription:
    """``desc`` with every zero offset moved by up to ±``max_offset`` rad (uniform) and the
    direction sign of ``flips`` random joints flipped: a robot whose file is wrong."""
    flipped = set(rng.choice(desc.joint_names, size=min(flips, desc.n_joints), replace=False).tolist()) if flips else set()
    joints = []
    for j in desc.joints:
        shift = int(round(rng.uniform(-max_offset, max_offset) * j.can.counts_per_rad))
        can = replace(j.can, zero_offset=j.can.zero_offset + shift, sign=-j.can.sign if j.name in flipped else j.can.sign)
        joints.append(replace(j, can=can))
    return replace(desc, joints=tuple(joints))


class EmulatedHands:
    """The operator for the emulated robot: puts a joint exactly at the requested mark, or
    at its hard stop (``stop_overtravel`` rad beyond the soft limit), as a person would by hand.

    Uses the emulator's hand-move call while the drives are disabled (no SYNC runs during
    joint calibration, so nothing else moves them).
    """

    def __init__(self, emulator, *, stop_overtravel: float = 0.05) -> None:  # emulator: drma_hw.can.emulator.DriveEmulator
        self.emulator = emulator
        self.overtravel = stop_overtravel
        self.targets: list[Target] = []

    def place(self, target: Target) -> None:
        self.targets.append(target)
        emu = self.emulator
        spec = emu.desc.joint(target.joint)
        q = {"mark": target.q, "lower_stop": spec.lower - self.overtravel, "upper_stop": spec.upper + self.overtravel}[target.kind]
        emu.set_position(target.joint, q)
