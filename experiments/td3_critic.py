"""Does the off-policy learner's critic know who will win, and which action it prefers on the demos? The
critic diagnostic of issue 30 (issue 29's, experiments/ppo_signal.py, for TD3's Q), on one checkpoint:

    python experiments/td3_critic.py \\
        --checkpoint=runs/resip_vs_korr/resip_td3_from_bc_w5/checkpoints/000020 \\
        --output=results/td3_critic/resip_td3_from_bc_w5_000020.json

It restores the checkpoint as `--resume` would (critics, policy, RNG; the demos relabelled or read from the
run's relabel cache) and collects `--rollouts` of the run's next iterations (the same envs, reset seeds and
exploration noise as training; the policy and critics unchanged between them), then reports:

    online   Q(x_t, a_base_t, a_exe_t) (the ensemble's mean) against each episode's eventual success at
             t = 100, 200, 300 (ROC AUC over each rollout's first episodes still running then: an iteration
             of 16 envs x 700 steps holds 16, ~2 of them winners at this base's rate), and the explained
             variance of Q against the discounted Monte-Carlo return of the rewards the env paid (the
             shaping included where the run has `env.reward_shaping`: Q's own target), on the rows whose
             episode ends inside the rollout, as ppo_signal.py does for V.
    demos    on every demo frame, Q of the expert's action, of the refined policy's deterministic action and
             of the base's own action: how often the critic ranks the expert's above the policy's and the
             policy's above the base's, and the mean gaps. The actor climbs Q: where Q prefers the policy's
             action to the expert's, only the BC term holds the actor near the demos.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from kl_sources import restored_trainer  # noqa: E402
from ppo_signal import SuccessRecorder, critic_diagnostics  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def q_values(algorithm: Any, x: Any, a_base: Any, action: Any, chunk: int = 8192) -> np.ndarray:
    """The critic ensemble's mean Q of (x, a_base, action) rows, in chunks (the demos hold ~10^5 rows)."""
    import torch

    out = []
    with torch.no_grad():
        for i in range(0, x.shape[0], chunk):
            rows = slice(i, i + chunk)
            q = algorithm.critic(algorithm._critic_input(x[rows], a_base[rows], action[rows]))
            out.append(q.mean(dim=0).cpu().numpy())
    return np.concatenate(out) if out else np.zeros(0)


def demo_preferences(algorithm: Any) -> dict[str, Any]:
    """Q of the expert's, the policy's and the base's action on every demo frame."""
    import torch

    policy, demos = algorithm.policy, algorithm.demos
    rows = demos.newest(len(demos))
    x, a_base, expert = rows["x"], rows["a_base"], rows["a_exe"]
    with torch.no_grad():
        acted = policy.executed_action(a_base, policy.residual_mean(x, a_base))
    q_expert = q_values(algorithm, x, a_base, expert)
    q_policy = q_values(algorithm, x, a_base, acted)
    q_base = q_values(algorithm, x, a_base, a_base)
    mask = policy.residual.action_mask
    scale = float(policy.config.action_scale)
    # The expert's action as far as the residual can reach it (the gap within the bound), as
    # experiments/residual_bc.py scores a residual.
    reachable = a_base + (expert - a_base).clamp(-scale, scale) * mask
    q_reachable = q_values(algorithm, x, a_base, reachable)
    gap_policy = ((acted - reachable) * mask).norm(dim=-1)
    gap_base = ((a_base - reachable) * mask).norm(dim=-1)
    return {
        "frames": int(x.shape[0]),
        "expert_over_policy": float(np.mean(q_expert > q_policy)),
        "policy_over_base": float(np.mean(q_policy > q_base)),
        "expert_over_base": float(np.mean(q_expert > q_base)),
        "reachable_expert_over_policy": float(np.mean(q_reachable > q_policy)),
        "mean_q": {
            "expert": float(q_expert.mean()),
            "reachable_expert": float(q_reachable.mean()),
            "policy": float(q_policy.mean()),
            "base": float(q_base.mean()),
        },
        "mean_q_gap_expert_minus_policy": float(np.mean(q_expert - q_policy)),
        "mean_q_gap_policy_minus_base": float(np.mean(q_policy - q_base)),
        # How far apart the actions are (normalized units, the residual's dimensions, to the reachable
        # expert action): a Q gap is read against the distance it spans.
        "mean_action_distance": {
            "policy_to_expert": float(gap_policy.mean()),
            "base_to_expert": float(gap_base.mean()),
        },
        # The share of the reachable gap the policy closes: residual_bc.py score's `gap_closed`.
        "demo_gap_closed": float(1.0 - (gap_policy.pow(2).sum() / gap_base.pow(2).sum().clamp(min=1e-12))),
    }


def td3_critic(source: Path, rollouts: int = 4, make_env: Any = None) -> dict[str, Any]:
    import torch
    from tqdm import tqdm

    from lerobot_korr.rl.evaluation import git_revision, machine_description

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="td3_critic_") as tmp:
        trainer = restored_trainer(source, Path(tmp), make_env)
        try:
            algorithm, cfg = trainer.algorithm, trainer.cfg
            if getattr(algorithm, "name", None) != "td3":
                raise ValueError(
                    f"{source} is a --algorithm={cfg.algorithm} run: this diagnostic reads TD3's critics "
                    "(experiments/ppo_signal.py reads PPO's value)"
                )
            if algorithm.demos is None:
                raise ValueError(f"{source}'s run has no td3.demo_datasets: there are no demo frames to rank")
            demos = demo_preferences(algorithm)
            collector = algorithm.collector
            recorder = SuccessRecorder(collector.vec_env)
            collector.vec_env = recorder
            steps, envs = cfg.steps_per_iteration, trainer.num_envs
            columns: dict[str, list[np.ndarray]] = {"q": [], "done": [], "reward": [], "success": []}
            for k in range(rollouts):
                # Rollout k: the reset seed and noise size of the run's (k + 1)-th next iteration; its
                # episodes are new columns (a rollout starts every env's episode afresh).
                recorder.success = []
                collector.reset(seed=trainer.reset_seed(trainer.iteration + k))
                env_steps = trainer.env_steps + k * steps * envs
                desc = f"rollout {k + 1}/{rollouts}"
                with tqdm(total=steps * envs, unit="step", desc=desc) as bar:
                    for t in range(steps):
                        collector.step(lambda a, s=env_steps: algorithm._noise(a, s), t)
                        env_steps += envs
                        bar.update(envs)
                collector.finish()
                rows = algorithm.replay.newest(steps)
                q = q_values(algorithm, rows["x"], rows["a_base"], rows["a_exe"])
                columns["q"].append(q.reshape(steps, envs))
                columns["done"].append(rows["ended"].cpu().numpy().reshape(steps, envs).astype(bool))
                columns["reward"].append(rows["reward"].cpu().numpy().reshape(steps, envs))
                columns["success"].append(np.stack(recorder.success))
            q, done, reward, success = (np.concatenate(columns[k], axis=1) for k in columns)
            online = critic_diagnostics(q, done, success, reward, cfg.td3.gamma)
            online["rollouts"] = rollouts
            online["successes"] = int((success & done).sum())
            online["episodes_ended"] = int(done.sum())
            iteration, env_steps_at = trainer.iteration, trainer.env_steps
        finally:
            trainer.close()
    return {
        "source": str(source),
        "iteration": iteration,
        "env_steps": env_steps_at,
        "dynamics": cfg.policy.dynamics,
        "bc_weight": cfg.td3.bc_weight,
        "online": online,
        "demos": demos,
        "torch_threads": torch.get_num_threads(),
        "wall_s": round(time.perf_counter() - t0, 1),
        "command": shlex.join(["python", "experiments/td3_critic.py", *sys.argv[1:]]),
        "git_revision": git_revision(REPO),
        "machine": machine_description(),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--checkpoint", type=Path, required=True, help="a TD3 run's checkpoint folder")
    parser.add_argument(
        "--rollouts", type=int, default=4, help="iterations' rollouts pooled (16 episodes each at 16 envs)"
    )
    parser.add_argument("--output", type=Path, required=True)
    args = parser.parse_args(argv)
    if args.rollouts < 1:
        parser.error("--rollouts must be >= 1")
    record = td3_critic(args.checkpoint, args.rollouts)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(record, indent=2) + "\n")
    online, demos = record["online"], record["demos"]
    print(
        f"online: {online['successes']} wins, EV vs MC {online['explained_variance_mc']:.3f}, "
        f"AUC {json.dumps(online['auc_of_value_for_success'])}"
    )
    print(
        f"demos: Q prefers the expert's action to the policy's on {demos['expert_over_policy']:.1%} of "
        f"{demos['frames']} frames, the policy's to the base's on {demos['policy_over_base']:.1%}"
    )
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
