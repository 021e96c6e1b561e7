"""The names of the built-in scenes and of the task families, defined once.

A module of its own with no imports, so the CLI can offer these names as choices without
loading MuJoCo or the scene builders.
"""

from __future__ import annotations

#: The paper's four task scenes (SPEC §7), built by :func:`drma_sim.scenes.build_scene`.
SCENE_NAMES: tuple[str, ...] = ("bottles-1", "bottles-2", "rope", "blocks")

#: Task families with seeded generators (:func:`drma_sim.families.generate_scene`).
FAMILIES: tuple[str, ...] = ("bottles", "blocks", "rope")
