"""MuJoCo digital twin of the DRMA robot.

Modules: ``scenes`` (the four task scenes and their layouts; ``realise`` builds any scene),
``scene_spec`` (a scene as plain data, its physical checks and reach by IK), ``scene_file``
(versioned TOML scene files; solvability is checked by a solver the caller passes in, see
``scene_file.Solver``), ``families`` (seeded task-family generators), ``scene_model`` (MJCF
building blocks), ``twin`` (physics with the servo model), ``suction``, ``success``
(predicates read from physics), ``backend`` (the ``mujoco`` backend), ``plant`` (the twin as
the drive emulator's plant), ``observe`` (where things are, from physics), ``render`` (PNG/MP4), ``demo`` (scripted
pick-and-place).

MuJoCo picks its OpenGL platform when it is first imported; the twin renders offscreen, so
EGL is chosen here unless the user has set ``MUJOCO_GL`` (e.g. ``osmesa``).
"""

import os as _os

_os.environ.setdefault("MUJOCO_GL", "egl")
