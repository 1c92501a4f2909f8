"""A GIF of two policies side by side on the same seed: by default the base and the refined KORR policy
on one_leg low with disturbance, so a reader sees what the residual changes.

    python experiments/side_by_side_video.py --left=policies/dp_one_leg_low \\
        --right=policies/refined/korr_stable_final --seed=500003 --disturbance --output=docs/base_vs_korr.gif

Both episodes start from the same seed and draw the base's diffusion noise from the same torch seed, so
the initial scene and the first chunks agree until the residual (or a diverging state) makes them differ.
Each side stops at its episode's end and shows whether it succeeded.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import mujoco
import numpy as np
import torch
from PIL import Image, ImageDraw

from lerobot_korr.envs.furniture_env import CONTROL_HZ, FurnitureEnv
from lerobot_korr.rl.rollout import observation_to_batch, policy_step
from lerobot_korr.scripts.evaluate import load_policy


def episode_frames(
    path: str,
    task: str,
    randomness: str,
    disturbance: bool,
    seed: int,
    size: int,
    every: int,
    camera: str,
    episode_length: int | None = None,
) -> tuple[list[np.ndarray], bool, int]:
    """Frames of one deterministic episode of the policy at `path` (every `every` steps), its success and
    its length in steps."""
    policy = load_policy(path)
    env = FurnitureEnv(
        task=task,
        randomness=randomness,
        disturbance=disturbance,
        render_quality="pretty",
        episode_length=episode_length,
    )
    renderer = mujoco.Renderer(env.world.model, size, size)
    obs, _ = env.reset(seed=seed)
    policy.reset()
    torch.manual_seed(seed)
    frames, success = [], False
    for step in range(env.episode_length):
        if step % every == 0:
            renderer.update_scene(env.world.data, camera=camera)
            frames.append(renderer.render().copy())
        batch = observation_to_batch({k: np.asarray(v)[None] for k, v in obs.items()}, "cpu")
        *_, action = policy_step(policy, batch, deterministic=True)
        obs, _, terminated, truncated, info = env.step(action[0])
        success = bool(info["is_success"])
        if terminated or truncated:
            break
    renderer.update_scene(env.world.data, camera=camera)
    frames.append(renderer.render().copy())
    renderer.close()
    env.close()
    return frames, success, step + 1


def _labelled(frame: np.ndarray, text: str) -> Image.Image:
    image = Image.fromarray(frame)
    draw = ImageDraw.Draw(image)
    draw.rectangle([0, 0, image.width, 16], fill=(0, 0, 0))
    draw.text((4, 2), text, fill=(255, 255, 255))
    return image


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--left", default="policies/dp_one_leg_low")
    # The last checkpoint of the default operator (stable A): the residual trained for the whole budget
    # (the best may be iteration 0's zero residual, the base itself).
    parser.add_argument("--right", default="policies/refined/korr_stable_final")
    parser.add_argument("--left_label", default="DP base")
    parser.add_argument("--right_label", default="DP + KORR residual")
    parser.add_argument("--task", default="one_leg")
    parser.add_argument("--randomness", default="low")
    parser.add_argument("--disturbance", action="store_true")
    parser.add_argument("--seed", type=int, default=500_000)
    parser.add_argument("--size", type=int, default=200, help="pixels per side")
    parser.add_argument("--every", type=int, default=4, help="keep one frame every this many env steps")
    parser.add_argument("--camera", default="front")
    parser.add_argument("--episode_length", type=int, default=None, help="default: the task's")
    parser.add_argument("--output", type=Path, default=Path("docs/base_vs_korr.gif"))
    args = parser.parse_args(argv)
    if args.every < 1 or args.size < 16:
        parser.error(f"--every must be >= 1 and --size >= 16, got {args.every} and {args.size}")

    sides = []
    for path, label in ((args.left, args.left_label), (args.right, args.right_label)):
        frames, success, steps = episode_frames(
            path,
            args.task,
            args.randomness,
            args.disturbance,
            args.seed,
            args.size,
            args.every,
            args.camera,
            args.episode_length,
        )
        sides.append((frames, label, success))
        print(f"{label} ({path}): {'success' if success else 'failure'} after {steps} steps")
    length = max(len(frames) for frames, _, _ in sides)
    combined = []
    for i in range(length):
        parts = []
        for frames, label, success in sides:
            ended = i >= len(frames) - 1
            status = (" - success" if success else " - failed") if ended else f" - step {i * args.every}"
            parts.append(_labelled(frames[min(i, len(frames) - 1)], label + status))
        canvas = Image.new("RGB", (sum(p.width for p in parts), parts[0].height))
        x = 0
        for part in parts:
            canvas.paste(part, (x, 0))
            x += part.width
        combined.append(canvas.quantize(colors=128, method=Image.Quantize.MEDIANCUT))
    args.output.parent.mkdir(parents=True, exist_ok=True)
    # `every` control steps per frame, played at twice real time.
    frame_ms = int(1000 * args.every / CONTROL_HZ / 2)
    combined[0].save(args.output, save_all=True, append_images=combined[1:], duration=frame_ms, loop=0)
    print(f"wrote {args.output} ({length} frames, {args.output.stat().st_size / 1e6:.1f} MB)")


if __name__ == "__main__":
    main()
