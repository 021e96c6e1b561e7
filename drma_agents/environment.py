"""What the runner executes steps on, and a purely symbolic implementation of it.

The runner does not know the backend. It sees an :class:`Environment`: ``observe()`` the
scene, ``execute()`` one step, ask ``success()``. The integration layer plugs the twin or the
CAN loop in behind this protocol (motion planning from the keyframes, streaming through the
safety supervisor); :class:`SymbolicEnvironment` applies the skill effects to the world
model so the runner, benchmarks and tests work without physics.

``execute`` gets the validated :class:`~drma_agents.validation.Keyframes` — or ``None`` in
the no-feedback ablation, where the plan was never validated. An environment must then apply
its own safety layer: :class:`SymbolicEnvironment` refuses a step that the validator would
refuse (as the real supervisor and physics would), and that step is wasted.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from drma_hw.scene import SceneLayout

from .skills import StepPlan, apply_step
from .validation import Keyframes, Validator
from .world import Observation, WorldState, goal_reached, initial_state


@dataclass(frozen=True)
class StepOutcome:
    """Result of executing one step: done or refused (why), and how long it took."""

    ok: bool
    reason: str = ""
    duration_s: float = 0.0


class Environment(Protocol):
    """The executor the runner drives (twin, CAN robot, or symbolic)."""

    def observe(self) -> Observation: ...

    def execute(self, plan: StepPlan, keyframes: Keyframes | None) -> StepOutcome: ...

    def success(self) -> bool: ...


@dataclass
class SymbolicEnvironment:
    """The world model as the world: steps change the symbolic state, nothing moves.

    ``safety`` is the validator used as the safety layer for unvalidated steps; the joint
    configuration follows the keyframes (home at start). ``executed`` lists what ran.
    """

    layout: SceneLayout
    safety: Validator
    q: np.ndarray
    state: WorldState = None  # type: ignore[assignment]  # None: the initial state, set in __post_init__
    executed: list[tuple[StepPlan, Keyframes]] = field(default_factory=list)
    refused: list[tuple[StepPlan, str]] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.state is None:
            self.state = initial_state(self.layout)
        self.q = np.asarray(self.q, dtype=float).copy()

    def observe(self) -> Observation:
        return Observation(
            objects={o.name: o.position for o in self.state.objects},
            holding={a.side: a.holding for a in self.state.arms},
            q=self.q.copy(),
            arms_at={a.side: a.at for a in self.state.arms},
        )

    def execute(self, plan: StepPlan, keyframes: Keyframes | None) -> StepOutcome:
        if keyframes is None:  # unvalidated (no-feedback ablation): the safety layer decides
            verdict = self.safety.validate_plan(plan, self.state, self.q)
            if not verdict.ok:
                reason = str(verdict.failure)
                self.refused.append((plan, reason))
                return StepOutcome(False, f"refused by the safety layer: {reason}")
            keyframes = verdict.keyframes
        self.state = apply_step(self.layout, self.state, plan)
        self.q = keyframes.q_final.copy()
        self.executed.append((plan, keyframes))
        return StepOutcome(True)

    def success(self) -> bool:
        return goal_reached(self.layout, self.state)
