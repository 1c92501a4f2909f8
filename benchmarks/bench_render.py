"""What the camera costs: the world's two render qualities side by side, and video in a stock `lerobot-eval`.

    python benchmarks/bench_render.py [--frames 40] [--episodes 10] [--batch-size 5] [--episode-length 40]

1. Frame time: the `front` camera at 128x128 in two envs, `render_quality="fast"` and `"pretty"`, kept in
   the same state (both replay the same expert actions) and rendering in turns, frame by frame; beside
   them the cost of one env step.
2. Evaluation: LeRobot's own evaluation loop (`eval_policy_all`, called with the arguments `lerobot-eval`
   passes it) of a small random diffusion base on `--batch-size` furniture envs in worker processes,
   `--episodes` episodes each time: with the 10 videos `lerobot-eval` records by default, once per
   quality, and without video (`lerobot-eval` records none only with `--eval.recording=true`). The
   variants take turns `--repeats` times; env steps/s over each whole evaluation, medians.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

QUALITIES = ("fast", "pretty")


def frame_times(frames: int) -> dict[str, list[float]]:
    """Seconds per 128x128 `front` frame for each quality, and per env step, in the same states."""
    from lerobot_korr.envs.experts import make_expert
    from lerobot_korr.envs.furniture_env import FurnitureEnv

    envs = {q: FurnitureEnv(render_quality=q) for q in QUALITIES}
    for env in envs.values():
        env.reset(seed=0)
        env.render()  # the first frame creates the GL context
    expert = make_expert(envs["fast"])
    expert.reset()
    times: dict[str, list[float]] = {"step": [], **{q: [] for q in QUALITIES}}
    for _ in range(frames):
        action = expert.act()
        for name, env in envs.items():
            start = time.perf_counter()
            env.step(action)
            if name == "fast":
                times["step"].append(time.perf_counter() - start)
        for name, env in envs.items():
            start = time.perf_counter()
            env.render()
            times[name].append(time.perf_counter() - start)
    for env in envs.values():
        env.close()
    return times


class StepCounter:
    """Counts the env steps of a vector env (each `step` call steps every env)."""

    def __init__(self, vec) -> None:
        self.steps = 0
        step = vec.step

        def counting_step(action):
            self.steps += vec.num_envs
            return step(action)

        vec.step = counting_step


def eval_rates(args: argparse.Namespace, out: Path) -> dict[str, list[float]]:
    import torch
    from lerobot.configs import PreTrainedConfig
    from lerobot.envs.factory import make_env_pre_post_processors
    from lerobot.policies.factory import make_policy, make_pre_post_processors
    from lerobot.scripts.lerobot_eval import eval_policy_all
    from policy_fixtures import make_diffusion_base

    from lerobot_korr.envs import FurnitureEnvConfig

    base_dir = make_diffusion_base(out / "dp", down_dims=(64, 128), num_inference_steps=8)
    env_cfgs = {
        q: FurnitureEnvConfig(task=args.task, episode_length=args.episode_length, render_quality=q)
        for q in QUALITIES
    }
    policy_cfg = PreTrainedConfig.from_pretrained(base_dir)
    policy_cfg.pretrained_path = base_dir
    policy_cfg.device = "cpu"
    policy = make_policy(cfg=policy_cfg, env_cfg=env_cfgs["fast"])
    policy.eval()
    preprocessor, postprocessor = make_pre_post_processors(
        policy_cfg,
        pretrained_path=str(base_dir),
        preprocessor_overrides={"device_processor": {"device": "cpu"}},
    )
    env_pre, env_post = make_env_pre_post_processors(env_cfg=env_cfgs["fast"], policy_cfg=policy_cfg)
    # (env quality, videos): without video nothing renders, so either env's quality is the same run.
    variants = {"no video": ("fast", 0), "video, fast": ("fast", 10), "video, pretty": ("pretty", 10)}
    rates: dict[str, list[float]] = {name: [] for name in variants}
    for repeat in range(args.repeats):
        for name, (quality, videos) in variants.items():
            # A fresh vector env each time, as lerobot-eval makes (the evaluation closes it).
            envs = env_cfgs[quality].create_envs(args.batch_size, use_async_envs=True)
            counter = StepCounter(envs["furniture"][0])
            start = time.perf_counter()
            with torch.no_grad():
                eval_policy_all(
                    envs=envs,
                    policy=policy,
                    env_preprocessor=env_pre,
                    env_postprocessor=env_post,
                    preprocessor=preprocessor,
                    postprocessor=postprocessor,
                    n_episodes=args.episodes,
                    max_episodes_rendered=videos,
                    videos_dir=out / f"videos_{repeat}_{quality}_{videos}",
                    return_episode_data=False,
                    start_seed=1000,
                )
            rates[name].append(counter.steps / (time.perf_counter() - start))
    return rates


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--frames", type=int, default=40, help="frames per quality (one per env step)")
    parser.add_argument("--task", default="one_leg")
    parser.add_argument("--episodes", type=int, default=10, help="episodes per evaluation")
    parser.add_argument("--batch-size", type=int, default=5, help="envs per evaluation (--eval.batch_size)")
    parser.add_argument("--episode-length", type=int, default=40, help="episode cap of the evaluation")
    parser.add_argument("--repeats", type=int, default=2, help="evaluations per variant, taking turns")
    parser.add_argument("--skip-eval", action="store_true", help="only the frame times")
    args = parser.parse_args()
    os.environ.setdefault("MUJOCO_GL", "egl")
    import lerobot_korr  # noqa: F401  (registers the furniture env)

    times = frame_times(args.frames)
    fast, pretty, step = (1000 * statistics.median(times[k]) for k in ("fast", "pretty", "step"))
    per_frame = statistics.median(p / f for p, f in zip(times["pretty"], times["fast"], strict=True))
    print(f"machine: {os.cpu_count()} cores; MUJOCO_GL={os.environ['MUJOCO_GL']}; one_leg low, 128x128 front")
    print(f"frame, render_quality=fast   : {fast:7.2f} ms  (median of {args.frames})")
    print(
        f"frame, render_quality=pretty : {pretty:7.2f} ms  {per_frame:.1f}x fast (median of per-frame ratios)"
    )
    print(f"env step (for scale)         : {step:7.2f} ms  pretty frame = {pretty / step:.1f} steps")
    if args.skip_eval:
        return

    with tempfile.TemporaryDirectory() as tmp:
        rates = eval_rates(args, Path(tmp))
    print(
        f"LeRobot eval loop: {args.episodes} episodes of {args.episode_length} steps on {args.batch_size} "
        f"async envs, small random diffusion base; {args.repeats} turns each, median env steps/s"
    )
    off = statistics.median(rates["no video"])
    for name, values in rates.items():
        rate = statistics.median(values)
        print(f"  {name:<14}: {rate:7.1f} env steps/s  ({rate / off:.0%} of no video)")


if __name__ == "__main__":
    main()
