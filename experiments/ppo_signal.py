"""Is there a policy gradient in a PPO iteration, and does the critic know who will win? The signal and
critic diagnostics of issue 29, on rollouts of one checkpoint:

    python experiments/ppo_signal.py --checkpoint=runs/resip_vs_korr/resip/checkpoints/000040 \\
        --rollouts=2 --output=results/ppo_signal/resip_000040.json

It restores the checkpoint as `--resume` would (or, given a run's train_config.json, builds the run's fresh
policy) and collects `--rollouts` independent rollouts of the run's next iteration (the same policy, reset
seeds of consecutive iterations). On each:

    signal   the first-epoch policy gradient (the gradient of PPO's surrogate at ratio 1, the actor and
             dynamics parameters): the cosine between the rollouts' gradients. Near 0, the update follows
             the sampling noise of one rollout; the ratio of the mean gradient's norm to the spread of
             the gradients says how many rollouts a direction would take. The same with the critic left
             out (`gradient_cosines_critic_free`: advantages are the rollout's own discounted returns to
             go): an untrained critic's values are a function of the state too, which two rollouts can
             agree on without any reward behind it.
    critic   V(x_t) against each episode's eventual success at t = 100, 200, 300 (ROC AUC over the
             episodes still running then), and the explained variance of V against Monte-Carlo returns
             of the rollout's rewards (no bootstrap), the target a critic should learn.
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

REPO = Path(__file__).resolve().parents[1]
AUC_STEPS = (100, 200, 300)


class SuccessRecorder:
    """The vector env, keeping every step's `is_success` (the buffer holds scaled, bootstrapped rewards)."""

    def __init__(self, vec_env: Any) -> None:
        self.vec_env, self.success = vec_env, []

    def step(self, actions: Any) -> Any:
        out = self.vec_env.step(actions)
        self.success.append(np.asarray(out[4]["is_success"], dtype=bool).copy())
        return out

    def __getattr__(self, name: str) -> Any:
        return getattr(self.vec_env, name)


def roc_auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """P(score of a random positive > score of a random negative), ties counting half; NaN without both."""
    positives, negatives = scores[labels], scores[~labels]
    if not positives.size or not negatives.size:
        return float("nan")
    greater = (positives[:, None] > negatives[None, :]).sum() + 0.5 * (positives[:, None] == negatives).sum()
    return float(greater / (positives.size * negatives.size))


def auc_interval(scores: np.ndarray, labels: np.ndarray, resamples: int = 2000, seed: int = 0) -> list[float]:
    """A 95 % percentile-bootstrap interval of `roc_auc` over the episodes (resampled with replacement;
    draws without both outcomes left out): with a handful of winners an AUC is rough, and this says how."""
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, scores.size, size=(resamples, scores.size))
    aucs = np.array([roc_auc(scores[d], labels[d]) for d in draws])
    aucs = aucs[~np.isnan(aucs)]
    if not aucs.size:
        return [float("nan"), float("nan")]
    return [float(np.percentile(aucs, 2.5)), float(np.percentile(aucs, 97.5))]


def episode_outcomes(done: np.ndarray, success: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per (t, env): the index of the step at which the episode running at t ends (or T for one still
    running), and whether it ends in success. `done`, `success`: (T, N) booleans."""
    steps, envs = done.shape
    end = np.full((steps, envs), steps, dtype=np.int64)
    won = np.zeros((steps, envs), dtype=bool)
    for env in range(envs):
        next_end, next_won = steps, False
        for t in range(steps - 1, -1, -1):
            if done[t, env]:
                next_end, next_won = t, bool(success[t, env])
            end[t, env], won[t, env] = next_end, next_won
    return end, won


def explained_variance_of_returns(
    values: np.ndarray, reward: np.ndarray, done: np.ndarray, gamma: float
) -> tuple[float, int]:
    """EV of `values` against the discounted return of `reward` over each episode's remaining steps (the
    rewards the buffer holds, shaping and normalization included: the critic's own target), on the rows
    whose episode ends inside the rollout (a still-running episode's return is unknown), and their count."""
    g = returns_to_go(reward, done, gamma)
    end, _ = episode_outcomes(done, np.zeros_like(done))
    valid = end < values.shape[0]
    target_var = float(np.var(g[valid])) if valid.any() else 0.0
    if target_var <= 0:
        return float("nan"), int(valid.sum())
    return 1.0 - float(np.var((g - values)[valid])) / target_var, int(valid.sum())


def critic_diagnostics(
    values: np.ndarray, done: np.ndarray, success: np.ndarray, reward: np.ndarray, gamma: float
) -> dict[str, Any]:
    """AUC of V(x_t) for eventual success at `AUC_STEPS` (episodes that started at t = 0 and still run at t)
    and the explained variance of V against the Monte-Carlo return of the rollout's rewards."""
    end, won = episode_outcomes(done, success)
    steps = values.shape[0]
    # The success reward's scale in the buffer (1, or 1 / the running return std when normalized): the
    # level a winning state's value is read against.
    scale = float(np.median(reward[success & done])) if (success & done).any() else 1.0
    explained_variance, rows = explained_variance_of_returns(values, reward, done, gamma)
    t_index = np.arange(steps)[:, None]
    first_episode_running = ~np.cumsum(done, axis=0).astype(bool) | (t_index == 0)
    auc = {}
    for t in AUC_STEPS:
        if t >= steps:
            continue
        alive = first_episode_running[t - 1] if t > 0 else np.ones(values.shape[1], dtype=bool)
        auc[str(t)] = {
            "auc": roc_auc(values[t, alive], won[t, alive]),
            "interval_95": auc_interval(values[t, alive], won[t, alive]),
            "episodes": int(alive.sum()),
            "winners": int(won[t, alive].sum()),
        }
    return {
        "auc_of_value_for_success": auc,
        "explained_variance_mc": explained_variance,
        "success_reward_scale": scale,
        "rows_with_mc_return": rows,
    }


def returns_to_go(reward: np.ndarray, done: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = r_t + gamma * (1 - done_t) * G_{t+1} per env column, 0 after the rollout's last step."""
    out = np.zeros_like(reward, dtype=np.float64)
    following = np.zeros(reward.shape[1])
    for t in range(reward.shape[0] - 1, -1, -1):
        following = reward[t] + gamma * (1.0 - done[t]) * following
        out[t] = following
    return out


def policy_gradient(trainer: Any, buffer: Any, advantages: Any = None) -> np.ndarray:
    """The gradient of PPO's surrogate at ratio 1 over the whole rollout, on the actor and dynamics
    parameters: mean over rows of -A_norm * grad log pi(residual | x, a_base), with the buffer's GAE
    advantages or the (T, N) `advantages` given."""
    import torch

    policy = trainer.policy
    params = list(trainer.opt.actor_params)
    advantages = (buffer.advantages if advantages is None else torch.as_tensor(advantages)).flatten().float()
    advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    x = buffer.x.reshape(-1, buffer.state_dim)
    a_base = buffer.a_base.reshape(-1, buffer.action_dim)
    residual = buffer.residual.reshape(-1, buffer.action_dim)
    policy.train()
    out = policy.get_action_and_value(x, a_base, residual=residual)
    loss = -(advantages * out.log_prob).mean()
    grads = torch.autograd.grad(loss, params, allow_unused=True)
    policy.eval()
    return torch.cat(
        [(g if g is not None else torch.zeros_like(p)).flatten() for g, p in zip(grads, params, strict=True)]
    ).numpy()


def pairwise_cosines(g: np.ndarray) -> list[float]:
    unit = g / np.linalg.norm(g, axis=1, keepdims=True).clip(min=1e-12)
    return [float(unit[i] @ unit[j]) for i in range(len(g)) for j in range(i + 1, len(g))]


def ppo_signal(source: Path, rollouts: int, make_env: Any = None) -> dict[str, Any]:
    import torch
    from tqdm import tqdm

    from lerobot_korr.rl.evaluation import git_revision, machine_description

    t0 = time.perf_counter()
    gradients, critic_free, critics, successes = [], [], [], []
    with tempfile.TemporaryDirectory(prefix="ppo_signal_") as tmp:
        trainer = restored_trainer(source, Path(tmp), make_env)
        recorder = SuccessRecorder(trainer.collector.vec_env)
        trainer.collector.vec_env = recorder
        cfg = trainer.cfg
        try:
            for k in range(rollouts):
                buffer = trainer.new_buffer()
                recorder.success = []
                trainer.collector.reset(seed=trainer.reset_seed(trainer.iteration + k))
                with tqdm(total=cfg.batch_size, unit="step", desc=f"rollout {k + 1}/{rollouts}") as bar:
                    trainer.collector.collect(buffer, on_step=bar.update)
                gradients.append(policy_gradient(trainer, buffer))
                success = np.stack(recorder.success)
                done = buffer.done.numpy().astype(bool)
                returns = returns_to_go(buffer.reward.numpy(), done.astype(np.float64), cfg.ppo.gamma)
                critic_free.append(policy_gradient(trainer, buffer, returns))
                successes.append(int((success & done).sum()))
                critics.append(
                    critic_diagnostics(
                        buffer.value.numpy(), done, success, buffer.reward.numpy(), cfg.ppo.gamma
                    )
                )
        finally:
            trainer.close()
    g = np.stack(gradients)
    cosines = pairwise_cosines(g)
    mean = g.mean(axis=0)
    spread = float(np.sqrt(((g - mean) ** 2).sum(axis=1).mean())) if len(g) > 1 else float("nan")
    return {
        "source": str(source),
        "iteration": trainer.iteration,
        "dynamics": cfg.policy.dynamics,
        "rollouts": rollouts,
        "rows_per_rollout": cfg.batch_size,
        "successes_per_rollout": successes,
        "gradient_cosines": cosines,
        "gradient_cosines_critic_free": pairwise_cosines(np.stack(critic_free)),
        "gradient_norms": [float(n) for n in np.linalg.norm(g, axis=1)],
        "mean_gradient_norm_over_spread": float(np.linalg.norm(mean)) / spread
        if spread > 0
        else float("nan"),
        "critic": critics,
        "torch_threads": torch.get_num_threads(),
        "wall_s": round(time.perf_counter() - t0, 1),
        "command": shlex.join(["python", "experiments/ppo_signal.py", *sys.argv[1:]]),
        "git_revision": git_revision(REPO),
        "machine": machine_description(),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--checkpoint", type=Path, required=True, help="checkpoint folder or train_config.json"
    )
    parser.add_argument("--rollouts", type=int, default=2)
    parser.add_argument("--output", type=Path, required=True)
    args = parser.parse_args(argv)
    if args.rollouts < 2:
        parser.error("--rollouts must be >= 2 (the signal is a cosine between rollouts)")
    record = ppo_signal(args.checkpoint, args.rollouts)
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(record, indent=2) + "\n")
    keys = ("gradient_cosines", "gradient_cosines_critic_free", "successes_per_rollout")
    print(json.dumps({k: record[k] for k in keys}))
    for k, critic in enumerate(record["critic"]):
        print(
            f"rollout {k}: EV vs MC {critic['explained_variance_mc']:.3f}, "
            f"AUC {critic['auc_of_value_for_success']}"
        )
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
