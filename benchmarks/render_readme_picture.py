"""Render a README picture: the expert mid-task, from two cameras, at three moments.

python benchmarks/render_readme_picture.py docs/world.png           # one_leg
python benchmarks/render_readme_picture.py docs/lamp.png lamp
"""

import sys

import mujoco
import numpy as np
from PIL import Image

from lerobot_korr.envs.experts import make_expert
from lerobot_korr.envs.furniture_env import FurnitureEnv

# Control steps to show, per task: one_leg squaring the tabletop, inserting, screwing; lamp carrying the
# bulb, screwing it, lowering the hood.
MOMENTS = {"one_leg": (8, 60, 130), "lamp": (40, 150, 416)}


def main(out: str, task: str = "one_leg") -> None:
    env = FurnitureEnv(task=task, randomness="med", render_quality="pretty")
    env.reset(seed=3)
    expert = make_expert(env)
    expert.reset()
    renderer = mujoco.Renderer(env.world.model, 360, 480)
    frames = []
    for step in range(max(MOMENTS[task]) + 1):
        env.step(expert.act())
        if step in MOMENTS[task]:
            views = []
            for camera in ("overview", "front"):
                renderer.update_scene(env.world.data, camera=camera)
                views.append(renderer.render().copy())
            frames.append(np.concatenate(views, axis=0))
    Image.fromarray(np.concatenate(frames, axis=1)).save(out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "docs/world.png", *sys.argv[2:3])
