"""What varies across the rope family's seeds, as the agents read it. Figures for docs/scenes.md.

    OPENBLAS_NUM_THREADS=1 python benchmarks/rope_variation.py --seeds 0-199

Per seed: which arms reach the spot of the left-lying and of the right-lying end, whether the
end named first lies on the robot's right, the marker pair, turn and length, how far the rope's
centre lies beside the groove's; and how many distinct first-round prompts the seeds give.
"""

from __future__ import annotations

import argparse
from collections import Counter


def _range(text: str) -> range:
    a, _, b = text.partition("-")
    return range(int(a), int(b or a) + 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=_range, default=_range("0-199"), help="A-B, inclusive (default 0-199)")
    args = ap.parse_args()

    from drma_agents.prompts import agent_system, agent_turn
    from drma_agents.world import initial_state
    from drma_hw.description import load_description
    from drma_agents.solvable import ValidatedSearch
    from drma_sim.families import generate_scene
    from drma_sim.scene_spec import Reach

    desc = load_description()
    reach = Reach.of(desc)
    patterns: Counter = Counter()
    pairs: Counter = Counter()
    flipped, yaws, lengths, beside, prompts = 0, [], [], [], set()
    for seed in args.seeds:
        scene = generate_scene("rope", seed, desc, solver=ValidatedSearch(desc), reach=reach)  # as bench --family draws it
        lay, src = scene.layout, scene.spec.extra["source"]
        ends = sorted(lay.objects, key=lambda o: -o.position[1])  # left-lying first
        patterns[tuple(",".join(lay.location(o.location).reachable_by) for o in ends)] += 1
        pairs[(ends[0].name, ends[1].name)] += 1
        flipped += ends[0].name > ends[1].name
        yaws.append(src["yaw"])
        lengths.append(src["rope_length"])
        beside.append(abs((ends[0].position[1] + ends[1].position[1]) / 2 - lay.location("groove").center[1]))
        prompts.add(agent_system(lay, "left") + agent_turn(lay, initial_state(lay), "left", 1, [], [], False))
    n = len(args.seeds)
    print(f"seeds {args.seeds.start}-{args.seeds.stop - 1} ({n})")
    print("spots reached by (left-lying, right-lying):", ", ".join(f"({a}; {b}) {k}" for (a, b), k in patterns.most_common()))
    print(f"end named first lies on the robot's right: {flipped}")
    print(f"ordered marker pairs: {len(pairs)}")
    print(f"turn {min(yaws):+.3f}..{max(yaws):+.3f} rad ({sum(abs(y) > 0.1 for y in yaws)} beyond 0.1), length {min(lengths):.3f}..{max(lengths):.3f} m")
    print(f"rope centre beside the groove's: {min(beside):.3f}..{max(beside):.3f} m ({sum(b > 0.05 for b in beside)} beyond 0.05)")
    print(f"distinct first-round prompts: {len(prompts)}")


if __name__ == "__main__":
    main()
