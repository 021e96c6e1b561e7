"""Calibration of the robot from measurements (SPEC §10).

- :mod:`.kinematic` — joint offsets and D-H length errors from measured tool positions
  (least squares, uncertainty, identifiability);
- :mod:`.joints` — encoder zero offsets and direction signs from readings at marked poses;
- :mod:`.writer` — a new, validated calibration file with a diff (comments kept);
- :mod:`.measurements` — the measurement CSV; :mod:`.synthetic` — rehearsal data.
"""
