"""Is a scene solvable? The optimum over the skill model, and whether that plan validates.

The skill model, its search and the validator live in ``drma_agents``; ``drma_sim`` does not
depend on them at import time (dependencies flow ``drma_agents -> drma_hw <- drma_sim``), so
they are imported here, when a check is asked for. Callers that compose both packages
themselves may pass any callable with the :data:`drma_sim.scene_file.Solver` signature.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from drma_hw.description import RobotDescription
from drma_hw.scene import SceneLayout

log = logging.getLogger(__name__)


def search_optimum(layout: SceneLayout, limit: int) -> int | None:
    """Fewest steps to the goal (arms home at the end) within ``limit``, or None."""
    from drma_agents.search import fewest_steps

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
        from drma_agents.search import fewest_steps
        from drma_agents.session import symbolic_world
        from drma_agents.validation import attractor_motion_check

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
