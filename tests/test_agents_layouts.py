"""Hand-built scene layouts for the agent tests, and the search optimum of each.

The agent layer takes any :class:`SceneLayout`; these are built by hand (same task rules as
the twin's scenes, paper §3.2/§3.3) so the agent tests do not depend on the physics twin.
Places are inside the suction-down workspace of the calibrated arms (x ≈ 0.33–0.48 m).
"""

from __future__ import annotations

from drma_hw.scene import Location, SceneLayout, SceneObject

from drma_agents.search import fewest_steps
from drma_agents.skills import Skill

TABLE_Z = 0.75
BOTH = ("left", "right")


def _loc(name: str, x: float, y: float, sx: float, sy: float, reach: tuple[str, ...], text: str) -> Location:
    return Location(name, (x, y, TABLE_Z), (sx, sy), reach, text)


def _bottle(name: str, x: float, y: float, loc: str) -> SceneObject:
    return SceneObject(name, "bottle", "cylinder", (0.025, 0.10), (x, y, TABLE_Z + 0.05), loc, BOTH, "a medicine bottle")


def bottles(variant: int) -> SceneLayout:
    locs = (
        _loc("start_left", 0.40, 0.14, 0.10, 0.10, ("left",), "where the left bottle starts"),
        _loc("start_right", 0.40, -0.14, 0.10, 0.10, ("right",), "where the right bottle starts"),
        _loc("area_left", 0.42, 0.32, 0.10, 0.10, ("left",), "the designated area on the left side"),
        _loc("area_right", 0.42, -0.32, 0.10, 0.10, ("right",), "the designated area on the right side"),
        _loc("central_area", 0.44, 0.0, 0.09, 0.30, BOTH, "the central area (room for two bottles)"),
    )
    objs = (_bottle("bottle_1", 0.40, 0.14, "start_left"), _bottle("bottle_2", 0.40, -0.14, "start_right"))
    if variant == 1:
        goal = {"bottle_1": "area_left", "bottle_2": "area_right"}
        task = "put each medicine bottle into the designated area on its own side"
    else:
        goal = {"bottle_1": "central_area", "bottle_2": "central_area"}
        task = "put both medicine bottles into the central area"
    return SceneLayout(f"bottles-{variant}", task, objs, locs, goal)


def rope() -> SceneLayout:
    locs = (
        _loc("rope_left", 0.38, 0.22, 0.08, 0.08, ("left",), "where the left end of the rope lies"),
        _loc("rope_right", 0.38, -0.22, 0.08, 0.08, ("right",), "where the right end of the rope lies"),
        _loc("groove", 0.44, 0.0, 0.06, 0.44, BOTH, "the groove the rope must lie in"),
    )
    end = ("box", (0.03, 0.03, 0.02))
    objs = (
        SceneObject("rope_end_1", "rope_end", *end, (0.38, 0.22, TABLE_Z + 0.01), "rope_left", BOTH, "left end of the rope"),
        SceneObject("rope_end_2", "rope_end", *end, (0.38, -0.22, TABLE_Z + 0.01), "rope_right", BOTH, "right end of the rope"),
    )
    return SceneLayout("rope", "lay the rope into the groove", objs, locs, {"rope_end_1": "groove", "rope_end_2": "groove"},
                       coupled=(("rope_end_1", "rope_end_2"),), constraints=("both arms grasp, move and place the two rope ends at the same time",))


def blocks() -> SceneLayout:
    left, right = ("left",), ("right",)
    names = [("left_of_platform_1", left), ("platform_1", left), ("right_of_platform_1", left), ("central_area", BOTH),
             ("left_of_platform_2", right), ("platform_2", right), ("right_of_platform_2", right)]
    locs = tuple(_loc(n, 0.40, 0.36 - 0.12 * i, 0.10, 0.12, r, n.replace("_", " ")) for i, (n, r) in enumerate(names))
    cube = ("box", (0.04, 0.04, 0.04))

    def block(name: str, kind: str, loc: str) -> SceneObject:
        c = next(lc for lc in locs if lc.name == loc).center
        return SceneObject(name, kind, *cube, (c[0], c[1], TABLE_Z + 0.02), loc, BOTH, kind.replace("_", " "))

    objs = (block("block_1", "block_type_1", "left_of_platform_1"), block("block_2", "block_type_1", "left_of_platform_2"),
            block("block_3", "block_type_2", "right_of_platform_1"))
    goal = {"block_1": "platform_1", "block_2": "platform_1", "block_3": "platform_2"}
    return SceneLayout("blocks", "sort the blocks: type 1 blocks onto platform 1, the type 2 block onto platform 2", objs, locs, goal,
                       constraints=("hand a block over through the central area when it is outside an arm's reach",))


LAYOUTS = {"bottles-1": lambda: bottles(1), "bottles-2": lambda: bottles(2), "rope": rope, "blocks": blocks}


def test_search_optimum_per_scene() -> None:
    got = {name: fewest_steps(make()).steps for name, make in LAYOUTS.items()}
    assert got == {"bottles-1": 3, "bottles-2": 3, "rope": 3, "blocks": 9}


def test_rope_optimum_moves_both_ends_together() -> None:
    plan = fewest_steps(rope()).plan
    assert plan is not None
    for step in plan:
        assert step.left.skill is step.right.skill  # grasp together, move together, place together
    assert plan[0].left.skill is Skill.GRASP and {plan[0].left.target, plan[0].right.target} == {"rope_end_1", "rope_end_2"}


def test_blocks_optimum_hands_over_through_the_central_area() -> None:
    plan = fewest_steps(blocks()).plan
    assert plan is not None
    moved_to_centre = [s for s in plan for a in (s.left, s.right) if a.skill is Skill.MOVE_TO and a.target == "central_area"]
    assert moved_to_centre, "block 2 and block 3 can only change hands through the central area"
