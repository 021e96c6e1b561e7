"""Is a scene solvable? The optimum over the skill model, and whether that plan validates.

The solvers that ``drma_sim`` asks for when it loads a scene file or generates a task family
(:class:`drma_sim.scene_file.Solver`: ``solver(layout, limit) -> fewest steps, or None``).
``drma_sim`` does not import them (dependencies flow ``drma_agents -> drma_hw <- drma_sim``):
the composition root (``drma_hw.cli``, the benchmarks, the tests) passes one in.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from drma_hw.description import RobotDescription
from drma_hw.scene import SceneLayout

from .search import fewest_steps
from .session import symbolic_world
from .validation import attractor_motion_check

log = logging.getLogger(__name__)


def search_optimum(layout: SceneLayout, limit: int) -> int | None:
    """Fewest steps to the goal (arms home at the end) within ``limit``, or None: the check
    of a scene file's ``max_steps``."""
    return fewest_steps(layout, max_steps=limit).steps


@dataclass(frozen=True)
class ValidatedSearch:
    """The optimum, accepted only if every step of the optimal plan passes the validator
    (IK and collisions at the key poses; ``motion_check="straight"`` checks the motions
    along the straight joint line, cheap; ``"attractor"`` along the motion layer's own
    path, as ``drma-hw run`` does, about 1 s per step). A plan that passes the search's
    symbolic rules can still be refused for an arm-arm collision; generators draw again."""

    desc: RobotDescription
    motion_check: str = "straight"

    def __call__(self, layout: SceneLayout, limit: int) -> int | None:
        result = fewest_steps(layout, max_steps=limit)
        if result.plan is None:
            return None
        validator, env = symbolic_world(self.desc, layout, motion_check=attractor_motion_check if self.motion_check == "attractor" else None)
        for i, step in enumerate(result.plan, 1):
            verdict = validator.validate_plan(step, env.state, env.q)
            if not verdict.ok:
                log.debug("%s: optimal step %d (%s) refused: %s", layout.name, i, step, verdict.failure)
                return None
            env.execute(step, verdict.keyframes)
        return result.steps if env.success() else None
