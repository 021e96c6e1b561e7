"""Calibration of the robot from measurements (SPEC §10).

- :mod:`.kinematic` — joint offsets and D-H length errors from measured tool positions
  (least squares, uncertainty, identifiability): ``calibrate_kinematics``;
- :mod:`.joints` — encoder zero offsets and direction signs from raw counts at marked poses
  and the hard stops: ``calibrate_joints`` over a ``CountsReader`` and an ``Operator``;
- :mod:`.encoders` — ``SdoCountsReader``: raw counts over SDO from disabled CiA 402 drives;
- :mod:`.writer` — a new, validated calibration file with a diff (comments kept), backups;
- :mod:`.measurements` — the measurement CSV; :mod:`.synthetic` — kinematic rehearsal data;
  :mod:`.rehearsal` — emulated drives with wrong offsets and simulated hands.

Nothing is imported here, so ``import drma_hw.calibrate.writer`` stays light.
"""
