"""Render the README's picture of the world: the expert mid-task on one_leg, from two cameras.

python benchmarks/render_readme_picture.py docs/world.png
"""

import sys

import mujoco
import numpy as np
from PIL import Image

from lerobot_korr.envs.experts import make_expert
from lerobot_korr.envs.furniture_env import FurnitureEnv


def main(out: str) -> None:
    env = FurnitureEnv(randomness="med", render_quality="pretty")
    env.reset(seed=3)
    expert = make_expert(env)
    expert.reset()
    renderer = mujoco.Renderer(env.world.model, 360, 480)
    frames = []
    for step in range(400):
        env.step(expert.act())
        if step in (8, 60, 130):
            views = []
            for camera in ("overview", "front"):
                renderer.update_scene(env.world.data, camera=camera)
                views.append(renderer.render().copy())
            frames.append(np.concatenate(views, axis=0))
    Image.fromarray(np.concatenate(frames, axis=1)).save(out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "docs/world.png")
