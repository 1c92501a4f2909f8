"""Render the README's pictures of the world: the expert mid-task, from two cameras, three moments.

python benchmarks/render_readme_picture.py docs/world.png                    # one_leg
python benchmarks/render_readme_picture.py docs/round_table.png --task round_table
python benchmarks/render_readme_picture.py docs/lamp.png --task lamp
"""

import argparse

import mujoco
import numpy as np
from PIL import Image

from lerobot_korr.envs.experts import make_expert
from lerobot_korr.envs.furniture_env import FurnitureEnv

# Control steps at which to take each task's three frames (seed 3, randomness med).
MOMENTS = {"one_leg": (8, 60, 130), "round_table": (40, 190, 400), "lamp": (40, 150, 416)}


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("out", nargs="?", default="docs/world.png")
    parser.add_argument("--task", default="one_leg", choices=list(MOMENTS))
    args = parser.parse_args()
    env = FurnitureEnv(task=args.task, randomness="med", render_quality="pretty")
    env.reset(seed=3)
    expert = make_expert(env)
    expert.reset()
    renderer = mujoco.Renderer(env.world.model, 360, 480)
    frames = []
    for step in range(max(MOMENTS[args.task]) + 1):
        env.step(expert.act())
        if step in MOMENTS[args.task]:
            views = []
            for camera in ("overview", "front"):
                renderer.update_scene(env.world.data, camera=camera)
                views.append(renderer.render().copy())
            frames.append(np.concatenate(views, axis=0))
    Image.fromarray(np.concatenate(frames, axis=1)).save(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
