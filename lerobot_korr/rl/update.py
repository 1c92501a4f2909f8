"""PPO's learning step (Algorithm 1): the actor's and the critic's optimizers with their learning-rate
schedule, and the PPO update with the Koopman (or MLP) dynamics loss on the same minibatches. Read
`ppo_update` top to bottom; the loss terms themselves are the pure functions of `ppo.py`, and
`algorithms/ppo.py` runs it once per iteration. `dynamics_relative_error_of` serves both learners."""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

from lerobot_korr.rl.buffer import RolloutBuffer
from lerobot_korr.rl.config import KORRTrainConfig
from lerobot_korr.rl.distributed import SINGLE_PROCESS, Distributed
from lerobot_korr.rl.ppo import (
    explained_variance,
    moments,
    normalize_advantages,
    ppo_losses,
    warmup_cosine_factor,
)
from lerobot_korr.rl.rollout import NonFiniteError


def _unique(params: Iterable[nn.Parameter], exclude: set[int] | None = None) -> list[nn.Parameter]:
    seen = set(exclude or ())
    out = []
    for p in params:
        if p.requires_grad and id(p) not in seen:
            seen.add(id(p))
            out.append(p)
    return out


def parameter_groups(policy: Any) -> tuple[list[nn.Parameter], list[nn.Parameter]]:
    """(actor + dynamics, critic) parameters, disjoint. The dynamics model trains with the actor: its
    Koopman loss and (unless `detach_dynamics_from_rl`) the actor's RL gradients both reach it."""
    actor = _unique([*policy.actor_parameters(), *policy.dynamics_parameters()])
    critic = _unique(policy.critic_parameters(), exclude={id(p) for p in actor})
    if not actor or not critic:
        raise ValueError("the policy has no trainable actor or critic parameters")
    return actor, critic


@dataclass
class Optimizers:
    actor: torch.optim.Optimizer
    critic: torch.optim.Optimizer
    actor_params: list[nn.Parameter]
    critic_params: list[nn.Parameter]


def make_optimizers(policy: Any, cfg: KORRTrainConfig) -> Optimizers:
    actor_params, critic_params = parameter_groups(policy)
    ppo = cfg.ppo
    return Optimizers(
        actor=torch.optim.AdamW(actor_params, lr=ppo.lr_actor, weight_decay=ppo.weight_decay, eps=1e-5),
        critic=torch.optim.AdamW(critic_params, lr=ppo.lr_critic, weight_decay=ppo.weight_decay, eps=1e-5),
        actor_params=actor_params,
        critic_params=critic_params,
    )


def learning_rates(cfg: KORRTrainConfig, iteration: int) -> tuple[float, float]:
    """(actor, critic) learning rates at an iteration: warm-up, then `ppo.lr_schedule` over its horizon."""
    ppo = cfg.ppo
    horizon = ppo.lr_horizon_iterations or cfg.num_iterations
    # A constant schedule is a cosine that never decays (min ratio 1).
    floor = 1.0 if ppo.lr_schedule == "constant" else ppo.min_lr_ratio
    lr_actor = ppo.lr_actor * warmup_cosine_factor(iteration, ppo.warmup_iterations_actor, horizon, floor)
    lr_critic = ppo.lr_critic * warmup_cosine_factor(iteration, ppo.warmup_iterations_critic, horizon, floor)
    return lr_actor, lr_critic


def set_learning_rates(opt: Optimizers, cfg: KORRTrainConfig, iteration: int) -> tuple[float, float]:
    """`learning_rates` set on the optimizers: a pure function of the iteration (nothing to checkpoint)."""
    lr_actor, lr_critic = learning_rates(cfg, iteration)
    for group in opt.actor.param_groups:
        group["lr"] = lr_actor
    for group in opt.critic.param_groups:
        group["lr"] = lr_critic
    return lr_actor, lr_critic


def ppo_update(
    policy: Any,
    buffer: RolloutBuffer,
    opt: Optimizers,
    cfg: KORRTrainConfig,
    generator: torch.Generator,
    train_actor: bool = True,
    dist: Distributed = SINGLE_PROCESS,
) -> dict[str, float]:
    """`update_epochs` passes of minibatch PPO + dynamics loss over the buffer; early stop at `target_kl`.

    Over several processes each rank holds its envs' rows of every minibatch. It computes its share of each
    of the minibatch's means (the mean over its rows, weighted by its part of the rows); the shares and
    their gradients are summed over the ranks, and every rank takes the same step. That is the update of
    one process holding every env, minibatch for minibatch; in one process the shares are the means.
    """
    ppo = cfg.ppo
    params = [*opt.actor_params, *opt.critic_params]
    sums: dict[str, float] = {}
    count = 0
    epochs_done = 0
    policy.train()
    for epoch in range(ppo.update_epochs):
        epoch_kl = []
        for minibatch_index, mb in enumerate(buffer.minibatches(ppo.num_minibatches, generator)):
            # The whole minibatch's advantage statistics and number of within-episode transitions.
            summed = dist.all_sum(torch.cat([moments(mb.advantages), mb.dynamics_mask.double().sum()[None]]))
            rows_share = mb.size / mb.global_size
            local_masked = float(mb.dynamics_mask.sum())
            # The dynamics loss is a mean over the masked rows (0 where a rank has none of them).
            masked_share = max(local_masked, 1.0) / max(float(summed[3]), 1.0)

            opt.actor.zero_grad(set_to_none=True)
            opt.critic.zero_grad(set_to_none=True)
            shares = torch.zeros(7, device=mb.advantages.device)
            if mb.size:  # a rank may hold none of a small minibatch's rows
                # Re-score the stored residual sample under the current actor, on the same (x, a_base).
                out = policy.get_action_and_value(mb.x, mb.a_base, residual=mb.residual)
                advantages = mb.advantages
                if ppo.norm_adv:
                    advantages = normalize_advantages(advantages, summed_moments=summed[:3])

                # The Koopman (or MLP) prediction loss on the same minibatch, on within-episode transitions
                # only. With weight 0 it is only logged, so no (zero) gradient reaches the dynamics.
                with torch.set_grad_enabled(ppo.dynamics_coef > 0):
                    dynamics_loss = policy.dynamics_loss(mb.x, mb.a_exe, mb.x_next, mask=mb.dynamics_mask)

                terms = ppo_losses(
                    out.log_prob,
                    mb.log_prob,
                    advantages,
                    out.value,
                    mb.returns,
                    out.entropy,
                    clip_coef=ppo.clip_coef,
                    vf_coef=ppo.vf_coef,
                    ent_coef=ppo.ent_coef,
                    old_value=mb.value,
                    clip_vloss=ppo.clip_vloss,
                )
                loss = rows_share * terms.total
                if ppo.dynamics_coef > 0:
                    loss = loss + ppo.dynamics_coef * masked_share * dynamics_loss
                loss.backward()
                shares = torch.stack(
                    [
                        rows_share * terms.policy_loss,
                        rows_share * terms.value_loss,
                        rows_share * terms.entropy,
                        masked_share * dynamics_loss,
                        loss,
                        rows_share * terms.approx_kl,
                        rows_share * terms.clip_fraction,
                    ]
                ).detach()
            policy_loss, value_loss, entropy, dynamics, total, approx_kl, clip_fraction = dist.sum_gradients(
                params, shares
            ).tolist()
            if not math.isfinite(total):
                parts = {"policy": policy_loss, "value": value_loss, "entropy": entropy, "dynamics": dynamics}
                raise NonFiniteError(
                    f"non-finite loss in epoch {epoch}, minibatch {minibatch_index}: {parts}"
                )

            # Clip each group on its own: the critic's large early value gradients must not shrink the
            # actor's step.
            actor_grad_norm = nn.utils.clip_grad_norm_(opt.actor_params, ppo.max_grad_norm)
            critic_grad_norm = nn.utils.clip_grad_norm_(opt.critic_params, ppo.max_grad_norm)
            if train_actor:
                opt.actor.step()
            opt.critic.step()

            values = {
                "loss/policy": policy_loss,
                "loss/value": value_loss,
                "loss/entropy": entropy,
                "loss/dynamics": dynamics,
                "loss/total": total,
                "ppo/approx_kl": approx_kl,
                "ppo/clip_fraction": clip_fraction,
                "grad_norm/actor": float(actor_grad_norm),
                "grad_norm/critic": float(critic_grad_norm),
            }
            for k, v in values.items():
                sums[k] = sums.get(k, 0.0) + v
            count += 1
            epoch_kl.append(approx_kl)
        epochs_done = epoch + 1
        # Early stop once the policy has moved too far from the one that collected the data. The KL is the
        # global one, so every rank leaves the loop at the same epoch.
        if ppo.target_kl is not None and sum(epoch_kl) / len(epoch_kl) > ppo.target_kl:
            break
    policy.eval()
    stats = {k: v / max(count, 1) for k, v in sums.items()}
    stats["ppo/epochs"] = epochs_done
    stats["ppo/explained_variance"] = explained_variance(
        buffer.value.flatten(), buffer.returns.flatten(), dist.all_sum
    )
    # A free Koopman A is unconstrained: its spectral radius says whether the latent rollout z' = A z + B a
    # can blow up over several steps (the stable parameterization keeps it <= 1).
    dynamics = getattr(policy, "dynamics", None)
    operator = getattr(dynamics, "operator", None)
    if operator is not None:
        stats["dynamics/spectral_radius_a"] = operator.spectral_radius()
    if dynamics is not None and any(True for _ in dynamics.parameters()):  # not ResiP's NoDynamics
        stats["dynamics/relative_error"] = dynamics_relative_error(policy, buffer, dist)
    return stats


@torch.no_grad()
def dynamics_relative_error(policy: Any, buffer: RolloutBuffer, dist: Distributed = SINGLE_PROCESS) -> float:
    """The dynamics model's one-step error on the rollout's within-episode transitions, divided by the
    variance of its targets (g(x') for Koopman, x' for the MLP): 1.0 is no better than predicting their
    mean. The raw loss is not comparable over training: a Koopman lift that shrinks lowers it without
    predicting any better."""
    return dynamics_relative_error_of(
        policy,
        buffer.x.reshape(-1, buffer.state_dim),
        buffer.a_exe.reshape(-1, buffer.action_dim),
        buffer.x_next.reshape(-1, buffer.state_dim),
        buffer.dynamics_mask.reshape(-1),
        dist,
    )


@torch.no_grad()
def dynamics_relative_error_of(
    policy: Any, x: Tensor, a: Tensor, x_next: Tensor, mask: Tensor, dist: Distributed = SINGLE_PROCESS
) -> float:
    """`dynamics_relative_error` on flat transitions (N, ...) with their mask (N,), summed over the ranks'
    shares: the off-policy learner measures it on an iteration's newest replay rows."""
    dynamics = policy.dynamics
    mask = mask.reshape(-1, 1).to(x.dtype)
    predicted = dynamics.imagine(x, a)
    target = dynamics.encode(x_next)
    squared_error = ((predicted - target).pow(2).mean(dim=-1, keepdim=True) * mask).sum()
    moments = torch.cat(
        [torch.stack([squared_error, mask.sum()]), (target * mask).sum(0), (target.pow(2) * mask).sum(0)]
    ).double()
    summed = dist.all_sum(moments)
    n = float(summed[1])
    if n == 0:
        return float("nan")
    dim = target.shape[-1]
    mean, mean_square = summed[2 : 2 + dim] / n, summed[2 + dim :] / n
    variance = float((mean_square - mean.pow(2)).clamp_min(0).mean())
    return float(summed[0]) / n / variance if variance > 0 else float("nan")
