"""Throughput of `lerobot-korr-train`'s loop, in one run with one vector env:

1. rollout steps/s: the furniture vector env driven by the frozen base (batched chunk inference) plus
   the residual, exactly as training collects (`RolloutCollector`, truncation bootstrap and buffer
   writes included);
2. env-only steps/s: the same vector env, reset with the same seed, replaying the actions the rollout
   executed, with no policy: the same physics, so the difference is the policy and the collector;
3. PPO update seconds per iteration (PPO + Koopman loss over that rollout buffer);
4. whole-loop training throughput = transitions / (rollout + update) seconds, against env-only.

Target: whole-loop throughput >= 50% of env-only throughput.

    python benchmarks/bench_train.py                              # a small diffusion base, one_leg low
    python benchmarks/bench_train.py --base-size paper            # the paper's U-Net (256, 512, 1024)
    python benchmarks/bench_train.py --base-path outputs/dp/pretrained_model --num-envs 16 --steps 200
    python benchmarks/bench_train.py --json results/bench_train.json

Without --base-path a randomly initialized diffusion base is built in a temp dir (weights don't change the
cost). "small": down_dims (64, 128), horizon 16, 8 inference steps; "paper": down_dims (256, 512, 1024),
horizon 32, 16 inference steps. Both execute 8-step chunks.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

BASES = {
    "small": dict(down_dims=(64, 128), horizon=16, num_inference_steps=8),
    "paper": dict(down_dims=(256, 512, 1024), horizon=32, num_inference_steps=16),
}


class RecordingEnv:
    """Passes everything to the vector env and keeps the actions it was stepped with."""

    def __init__(self, vec):
        self.vec, self.actions = vec, []

    def __getattr__(self, name):
        return getattr(self.vec, name)

    def step(self, actions):
        self.actions.append(np.array(actions, copy=True))
        return self.vec.step(actions)


def hold_action(obs: dict[str, np.ndarray]) -> np.ndarray:
    # agent_pos = tcp xyz (3), rot6d (6), velocities (6), gripper width (1); an action = pose (9) + gripper.
    agent = obs["agent_pos"]
    return np.concatenate([agent[:, :9], np.zeros((agent.shape[0], 1))], axis=1).astype(np.float32)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="one_leg")
    parser.add_argument("--randomness", default="low")
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--num-workers", type=int, default=2)
    parser.add_argument("--steps", type=int, default=160, help="env steps per env in each measurement")
    parser.add_argument("--base-path", type=Path, default=None)
    parser.add_argument("--base-size", choices=sorted(BASES), default="small")
    parser.add_argument("--update-epochs", type=int, default=10)
    parser.add_argument("--num-minibatches", type=int, default=4)
    parser.add_argument("--torch-threads", type=int, default=None, help="default: torch's (one per core)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    import lerobot_korr  # noqa: F401
    from lerobot_korr.envs import FurnitureEnvConfig, make_vector_env
    from lerobot_korr.policy.configuration_korr import KORRConfig
    from lerobot_korr.policy.modeling_korr import KORRPolicy
    from lerobot_korr.rl.buffer import RolloutBuffer
    from lerobot_korr.rl.config import KORRTrainConfig, PPOConfig
    from lerobot_korr.rl.normalize import RewardNormalizer
    from lerobot_korr.rl.rollout import RolloutCollector
    from lerobot_korr.rl.trainer import make_optimizers, ppo_update

    if args.torch_threads is not None:
        torch.set_num_threads(args.torch_threads)
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        base_path = args.base_path
        if base_path is None:
            from policy_fixtures import make_diffusion_base

            base_path = make_diffusion_base(Path(tmp) / "base", n_action_steps=8, **BASES[args.base_size])
        env_cfg = FurnitureEnvConfig(task=args.task, randomness=args.randomness)
        policy = KORRPolicy(KORRConfig(device="cpu", base_policy_path=str(base_path)))
        policy.eval()
        vec = make_vector_env(env_cfg, num_envs=args.num_envs, num_workers=args.num_workers)
        try:
            n = args.num_envs
            # A short warm-up first: the first steps pay for lazy initialization.
            obs, _ = vec.reset(seed=0)
            for _ in range(5):
                obs, *_ = vec.step(hold_action(obs))

            # 1. rollout with base + residual, as the trainer collects.
            cfg = KORRTrainConfig(
                env=env_cfg,
                policy=policy.config,
                # No KL early stop: time every configured epoch (the worst case of an iteration).
                ppo=PPOConfig(
                    update_epochs=args.update_epochs, num_minibatches=args.num_minibatches, target_kl=None
                ),
                num_envs=n,
                num_workers=args.num_workers,
                steps_per_iteration=args.steps,
                output_dir=Path(tmp) / "run",
            )
            recording = RecordingEnv(vec)
            collector = RolloutCollector(
                recording,
                policy,
                n,
                "cpu",
                cfg.ppo.gamma,
                cfg.ppo.gae_lambda,
                RewardNormalizer(n, 0.999, 10.0, False),
            )
            collector.reset(seed=1)
            buffer = RolloutBuffer(args.steps, n, policy.state_dim, policy.action_dim)
            t0 = time.perf_counter()
            collector.collect(buffer)
            rollout_s = time.perf_counter() - t0
            rollout_sps = n * args.steps / rollout_s

            # 2. env only: the same episodes' physics (same reset seed, same actions), no policy.
            vec.reset(seed=1)
            t0 = time.perf_counter()
            for actions in recording.actions:
                vec.step(actions)
            env_sps = n * args.steps / (time.perf_counter() - t0)

            # 3. the PPO update over that buffer.
            opt = make_optimizers(policy, cfg)
            t0 = time.perf_counter()
            stats = ppo_update(policy, buffer, opt, cfg, torch.Generator().manual_seed(0))
            update_s = time.perf_counter() - t0
        finally:
            vec.close()

    loop_sps = n * args.steps / (rollout_s + update_s)
    result = {
        "task": args.task,
        "num_envs": n,
        "num_workers": args.num_workers,
        "steps_per_env": args.steps,
        "base": str(args.base_path) if args.base_path else f"random diffusion ({args.base_size})",
        "env_only_sps": env_sps,
        "rollout_sps": rollout_sps,
        "update_s_per_iteration": update_s,
        "update_epochs_run": stats["ppo/epochs"],
        "whole_loop_sps": loop_sps,
        "whole_loop_fraction_of_env_only": loop_sps / env_sps,
        "target_met": loop_sps >= 0.5 * env_sps,
    }
    print(f"rollout (base+res.): {rollout_sps:8.1f} env steps/s  ({result['base']})")
    print(
        f"env-only:            {env_sps:8.1f} env steps/s  (same actions replayed; {n} envs, "
        f"{args.num_workers} processes)"
    )
    print(
        f"PPO update:          {update_s:8.2f} s/iteration  ({n * args.steps} transitions, "
        f"{stats['ppo/epochs']} epochs x {args.num_minibatches} minibatches)"
    )
    print(
        f"whole loop:          {loop_sps:8.1f} env steps/s  = {100 * loop_sps / env_sps:.0f}% of env-only "
        f"(target >= 50%: {'met' if result['target_met'] else 'NOT met'})"
    )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
