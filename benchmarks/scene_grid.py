"""Render eight generated scenes into one picture for docs/scenes.md.

    MUJOCO_GL=egl python benchmarks/scene_grid.py -o docs/scenes/grid.png

Each tile is the twin's top camera at the start of the scene (robot at the top of the tile, its
left arm on the right of the picture), titled with family, seed and what the seed drew.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

TILES = (
    ("bottles", 1000, {}),
    ("bottles", 1001, {}),
    ("bottles", 1002, {"bottles": 4, "kinds": 2}),
    ("bottles", 1003, {"bottles": 3, "kinds": 3}),
    ("blocks", 1000, {}),
    ("blocks", 1001, {"blocks": 3}),
    ("rope", 1000, {}),
    ("rope", 1001, {}),
)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-o", "--out", type=Path, default=Path("docs/scenes/grid.png"))
    args = ap.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from drma_agents.solvable import ValidatedSearch
    from drma_hw.description import load_description
    from drma_sim.families import generate_scene, hand_overs
    from drma_sim.render import Camera
    from drma_sim.scene_spec import Reach
    from drma_sim.twin import Twin

    desc = load_description()
    reach = Reach.of(desc)
    fig, axes = plt.subplots(2, 4, figsize=(14, 8.4))
    for ax, (family, seed, options) in zip(axes.flat, TILES):
        scene = generate_scene(family, seed, desc, solver=ValidatedSearch(desc), reach=reach, **options)
        tw = Twin(scene)
        with Camera(tw.model, "top", (640, 400)) as cam:  # (height, width)
            image = cam.frame(tw.data)
        lay = scene.layout
        src = scene.spec.extra["source"]
        more = ""
        if family == "bottles":
            what = f"{src['bottles']} bottles, {src['kinds']} kinds, {src['pre_placed']} in place"
        elif family == "blocks":
            what = f"{src['blocks']} blocks ({src['type_1']} type 1, {src['type_2']} type 2)"
        else:
            marker = src["left_end"].removeprefix("rope_end_")
            what = f"rope {src['rope_length'] * 100:.0f} cm, turned {src['yaw']:+.2f} rad"
            more = f"{marker} end on the robot's left\n"
        ax.imshow(image[20:330, :])  # the robot and the near half of the table, where the scenes lie
        ax.set_title(f"{family} seed {seed}: {what}\n{more}hand-overs {len(hand_overs(lay))}, optimum {src['optimum']}, limit {lay.max_steps}", fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=80)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
