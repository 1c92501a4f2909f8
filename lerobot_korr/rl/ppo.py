"""The PPO pieces of appendix G: GAE, the clipped surrogate, the value loss, the entropy bonus, and the
learning-rate schedule. Pure functions of tensors, so each is tested against hand-computed cases."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor


def compute_gae(
    rewards: Tensor,
    values: Tensor,
    dones: Tensor,
    next_value: Tensor,
    gamma: float,
    gae_lambda: float,
) -> tuple[Tensor, Tensor]:
    """Generalized advantage estimates and value targets for a (T, N) rollout.

    `dones[t]` is 1 where the transition taken at step t ended its episode (terminated or truncated): the
    next row then belongs to a new episode, so nothing is bootstrapped across it. A truncated episode's
    value is not lost: the collector has already added `gamma * V(final_obs)` to that step's reward.
    `next_value` (N,) is V of the observation that follows the last row.

    Returns (advantages, returns) with `returns = advantages + values`, the critic's targets V_hat.
    """
    if not (rewards.shape == values.shape == dones.shape) or rewards.ndim != 2:
        raise ValueError(
            f"rewards, values, dones must share a (T, N) shape, got {tuple(rewards.shape)}, "
            f"{tuple(values.shape)}, {tuple(dones.shape)}"
        )
    if next_value.shape != rewards.shape[1:]:
        raise ValueError(
            f"next_value must have shape {tuple(rewards.shape[1:])}, got {tuple(next_value.shape)}"
        )
    num_steps = rewards.shape[0]
    advantages = torch.zeros_like(rewards)
    last_gae = torch.zeros_like(next_value)
    for t in reversed(range(num_steps)):
        following_value = next_value if t == num_steps - 1 else values[t + 1]
        continues = 1.0 - dones[t].to(rewards.dtype)
        delta = rewards[t] + gamma * following_value * continues - values[t]
        last_gae = delta + gamma * gae_lambda * continues * last_gae
        advantages[t] = last_gae
    return advantages, advantages + values


@dataclass
class PPOLossTerms:
    """The terms of one minibatch's PPO objective (all scalars) plus diagnostics."""

    total: Tensor
    policy_loss: Tensor
    value_loss: Tensor
    entropy: Tensor
    approx_kl: Tensor
    clip_fraction: Tensor


def moments(values: Tensor) -> Tensor:
    """(count, sum, sum of squares) in float64: summed over ranks, they give the global mean and std."""
    values = values.detach().to(torch.float64)
    return torch.stack(
        [
            torch.tensor(values.numel(), dtype=torch.float64, device=values.device),
            values.sum(),
            values.square().sum(),
        ]
    )


def mean_std(summed: Tensor) -> tuple[float, float]:
    """Mean and (unbiased) std from `moments`; the std of fewer than 2 values is taken as undefined (nan)."""
    count, total, squares = (float(v) for v in summed)
    mean = total / count
    if count < 2:
        return mean, math.nan
    return mean, math.sqrt(max(squares - count * mean * mean, 0.0) / (count - 1))


def normalize_advantages(
    advantages: Tensor, summed_moments: Tensor | None = None, eps: float = 1e-8
) -> Tensor:
    """Zero-mean, unit-std advantages. The statistics are those of `summed_moments` (the `moments` of the
    whole minibatch, summed over the ranks that hold it) or else of `advantages` itself. A single-element
    batch is only centred (its std is undefined)."""
    mean, std = mean_std(moments(advantages) if summed_moments is None else summed_moments)
    centred = advantages - mean
    if math.isnan(std):
        return centred
    return centred / (std + eps)


def ppo_losses(
    new_log_prob: Tensor,
    old_log_prob: Tensor,
    advantages: Tensor,
    new_value: Tensor,
    returns: Tensor,
    entropy: Tensor,
    *,
    clip_coef: float,
    vf_coef: float,
    ent_coef: float,
    old_value: Tensor | None = None,
    clip_vloss: bool = False,
) -> PPOLossTerms:
    """The minimized objective -L_ppo = -L_clip + c1 L_vf - c2 L_S, each term a mean over the rows given.

    `advantages` are used as given (normalize them before, per minibatch, if wanted).
    """
    # Probability ratio r_t = pi_new(a|x) / pi_old(a|x), from log-probabilities for stability.
    log_ratio = new_log_prob - old_log_prob
    ratio = log_ratio.exp()

    # Clipped surrogate: the pessimistic (elementwise max of the negated) of the unclipped and clipped terms.
    unclipped = -advantages * ratio
    clipped = -advantages * torch.clamp(ratio, 1.0 - clip_coef, 1.0 + clip_coef)
    policy_loss = torch.max(unclipped, clipped).mean()

    # Value loss (V(x_t) - V_hat_t)^2, optionally clipped around the rollout-time value like the policy.
    if clip_vloss:
        if old_value is None:
            raise ValueError("clip_vloss needs old_value")
        value_clipped = old_value + torch.clamp(new_value - old_value, -clip_coef, clip_coef)
        value_loss = torch.max((new_value - returns) ** 2, (value_clipped - returns) ** 2).mean()
    else:
        value_loss = ((new_value - returns) ** 2).mean()

    entropy_mean = entropy.mean()
    total = policy_loss + vf_coef * value_loss - ent_coef * entropy_mean

    # Diagnostics, without gradients: the low-variance KL estimator (r - 1) - log r, and how often the
    # ratio left the trust region.
    with torch.no_grad():
        approx_kl = ((ratio - 1.0) - log_ratio).mean()
        clip_fraction = ((ratio - 1.0).abs() > clip_coef).float().mean()
    return PPOLossTerms(
        total=total,
        policy_loss=policy_loss,
        value_loss=value_loss,
        entropy=entropy_mean,
        approx_kl=approx_kl,
        clip_fraction=clip_fraction,
    )


def explained_variance(
    predicted: Tensor, target: Tensor, sum_over_ranks: Callable[[Tensor], Tensor] = lambda m: m
) -> float:
    """1 - Var[target - predicted] / Var[target]: 1 is a perfect critic, <= 0 no better than a constant.
    `sum_over_ranks` sums the moments of each rank's share, so the variances are the global ones."""
    summed = sum_over_ranks(torch.cat([moments(target), moments(target - predicted)]))
    var_target = mean_std(summed[:3])[1] ** 2
    if not var_target > 0:
        return float("nan")
    return float(1.0 - mean_std(summed[3:])[1] ** 2 / var_target)


def warmup_cosine_factor(iteration: int, warmup: int, total: int, min_ratio: float) -> float:
    """Learning-rate multiplier at a (0-based) iteration: linear warm-up over `warmup` iterations from
    1/(warmup+1), then a cosine decay from 1 towards `min_ratio`, reached just after the last iteration
    (so the last iteration still learns)."""
    if warmup > 0 and iteration < warmup:
        return (iteration + 1) / (warmup + 1)
    decay_len = max(1, total - warmup)
    progress = min(1.0, max(0.0, (iteration - warmup) / decay_len))
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))
