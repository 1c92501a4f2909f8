"""The trainable side of `korr`: the Gaussian residual actor, the critic, and the dynamics it conditions on.

Everything here lives in the frozen base's normalized spaces: x is the (clipped) normalized state vector and
a_base the normalized base action. The dynamics choice (`koopman`, `mlp`, `none`; see `koopman.py`) only
changes what the actor sees, `dynamics.imagine(x, a_base)`. Its state dict is exactly what a `korr` save
stores in `model.safetensors`.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import NamedTuple

import torch
from torch import Tensor, nn
from torch.distributions import Normal

from .configuration_korr import KORRConfig
from .koopman import KoopmanDynamics, MLPDynamics, NoDynamics, make_activation


class KORRActionValue(NamedTuple):
    residual: Tensor
    log_prob: Tensor
    entropy: Tensor
    value: Tensor
    mean: Tensor


def _layer(in_dim: int, out_dim: int, std: float, bias: bool = True, bias_const: float = 0.0) -> nn.Linear:
    layer = nn.Linear(in_dim, out_dim, bias=bias)
    if std == 0.0:
        nn.init.zeros_(layer.weight)
    else:
        nn.init.orthogonal_(layer.weight, gain=std)
    if bias:
        nn.init.constant_(layer.bias, bias_const)
    return layer


def _mlp(
    in_dim: int,
    hidden: int,
    num_layers: int,
    out_dim: int,
    activation: str,
    last_std: float,
    last_bias: bool,
    last_bias_const: float = 0.0,
) -> nn.Sequential:
    layers: list[nn.Module] = []
    width = in_dim
    for _ in range(num_layers):
        layers += [_layer(width, hidden, std=math.sqrt(2)), make_activation(activation)]
        width = hidden
    layers.append(_layer(width, out_dim, std=last_std, bias=last_bias, bias_const=last_bias_const))
    return nn.Sequential(*layers)


def make_dynamics(config: KORRConfig, state_dim: int, action_dim: int) -> nn.Module:
    """The dynamics model `config.dynamics` names (see `koopman.py` for their shared interface)."""
    if config.dynamics == "koopman":
        return KoopmanDynamics(
            state_dim,
            action_dim,
            config.obs_lift_dim,
            hidden_dims=tuple(config.lift_hidden_dims),
            parameterization=config.koopman_operator,
            init_std=config.koopman_init_std,
            max_spectral_norm=config.koopman_max_spectral_norm,
        )
    if config.dynamics == "mlp":
        return MLPDynamics(state_dim, action_dim, config.mlp_dynamics_hidden_dim)
    return NoDynamics(state_dim, action_dim)


class KORRResidual(nn.Module):
    """Residual actor pi_res(dynamics.imagine(x, a_base)), critic V(x) or V(x, a_base), and the dynamics.

    get_action_and_value(x, a_base, residual=None, deterministic=False, noise=None) -> KORRActionValue
    get_value(x, a_base=None) -> (B,)           a_base is required with critic_input="state_base_action"
    residual_mean(x, a_base) -> (B, A)          the actor's mean (tanh-squashed with residual_squash="tanh")
    execution_residual(x, a_base) -> (B, A)     the residual executed per step (no critic)
    executed_action(a_base, residual) -> (B, A) a_base + action_scale * residual
    imagine(x, a) / dynamics_loss(x, a, x_next, mask)
    actor_parameters() / critic_parameters() / dynamics_parameters()   disjoint, for separate optimizers
    set_goal(x)                                  for a goal-conditioned actor
    """

    def __init__(self, config: KORRConfig, state_dim: int, action_dim: int) -> None:
        super().__init__()
        self.config = config
        self.state_dim = state_dim
        self.action_dim = action_dim
        self.dynamics = make_dynamics(config, state_dim, action_dim)
        actor_in = self.dynamics.output_dim
        if config.goal_conditioned:
            actor_in += self.dynamics.encoded_dim
            self.register_buffer("goal", torch.zeros(state_dim))
            self.register_buffer("goal_is_set", torch.zeros((), dtype=torch.bool))
        self.actor_mean = _mlp(
            actor_in,
            config.actor_hidden_size,
            config.actor_num_layers,
            action_dim,
            config.actor_activation,
            last_std=config.actor_last_layer_std,
            last_bias=config.actor_bias_on_last_layer,
        )
        if config.init_log_std_per_dim and len(config.init_log_std_per_dim) != action_dim:
            raise ValueError(
                f"init_log_std_per_dim has {len(config.init_log_std_per_dim)} values, the base's action "
                f"has {action_dim} dimensions"
            )
        if config.residual_action_dims and max(config.residual_action_dims) >= action_dim:
            raise ValueError(
                f"residual_action_dims {tuple(config.residual_action_dims)} names dimensions outside the "
                f"base's {action_dim}-dimensional action"
            )
        if config.init_log_std_per_dim:
            log_std = torch.tensor(config.init_log_std_per_dim, dtype=torch.float32)
        else:
            log_std = torch.full((action_dim,), float(config.init_log_std))
        # 1 where the residual acts, 0 where the base's action passes through untouched. Not saved: the
        # config rebuilds it.
        mask = torch.zeros(action_dim) if config.residual_action_dims else torch.ones(action_dim)
        mask[list(config.residual_action_dims)] = 1.0
        self.register_buffer("action_mask", mask, persistent=False)
        if config.learn_std:
            self.actor_log_std = nn.Parameter(log_std)
        else:
            self.register_buffer("actor_log_std", log_std)
        critic_in = state_dim + (action_dim if config.critic_input == "state_base_action" else 0)
        self.critic = _mlp(
            critic_in,
            config.critic_hidden_size,
            config.critic_num_layers,
            1,
            config.critic_activation,
            last_std=config.critic_last_layer_std,
            last_bias=True,
            last_bias_const=config.critic_last_layer_bias_const,
        )

    # ------------------------------------------------------------------ parameter groups

    def actor_parameters(self) -> Iterator[nn.Parameter]:
        yield from self.actor_mean.parameters()
        if isinstance(self.actor_log_std, nn.Parameter):
            yield self.actor_log_std

    def critic_parameters(self) -> Iterator[nn.Parameter]:
        yield from self.critic.parameters()

    def dynamics_parameters(self) -> Iterator[nn.Parameter]:
        yield from self.dynamics.parameters()

    # ------------------------------------------------------------------ goal

    def set_goal(self, x: Tensor) -> None:
        """Set the goal of a goal-conditioned actor: one normalized state (1, state_dim) or (state_dim,)."""
        if not self.config.goal_conditioned:
            raise ValueError("set_goal needs a policy built with goal_conditioned=True")
        x = x.reshape(-1, self.state_dim)
        if x.shape[0] != 1:
            raise ValueError(f"the goal must be a single state, got {x.shape[0]}")
        if not bool(torch.isfinite(x).all()):
            raise ValueError("the goal state contains NaN or infinite values")
        self.goal.copy_(x[0].detach())
        self.goal_is_set.fill_(True)

    # ------------------------------------------------------------------ actor, critic, dynamics

    def imagine(self, x: Tensor, a: Tensor) -> Tensor:
        """What the actor conditions on: z' (koopman), x' (mlp) or [x, a] (none)."""
        return self.dynamics.imagine(x, a)

    def actor_input(self, x: Tensor, a_base: Tensor) -> Tensor:
        features = self.imagine(x, a_base)
        if self.config.detach_dynamics_from_rl:
            features = features.detach()
        if self.config.goal_conditioned:
            if not bool(self.goal_is_set):
                raise RuntimeError(
                    "goal_conditioned=True but no goal was set; call policy.set_goal(...) first"
                )
            goal = self.dynamics.encode(self.goal.unsqueeze(0))
            if self.config.detach_dynamics_from_rl:
                goal = goal.detach()
            features = torch.cat([features, goal.expand(features.shape[0], -1)], dim=-1)
        return features

    def residual_mean(self, x: Tensor, a_base: Tensor) -> Tensor:
        """The actor's mean residual, zero on the dimensions outside `residual_action_dims`; with
        `residual_squash="tanh"` it is tanh of the MLP's output, in [-1, 1].

        Every acting path (`get_action_and_value`, `execution_residual`, so the rollouts, the evaluation,
        `select_action` and `predict_action_chunk`) starts from this mean, so a save acts the same whichever
        algorithm trained it. tanh(0) = 0: the zero-initialized head still starts at the base's action."""
        mean = self.actor_mean(self.actor_input(x, a_base))
        if self.config.residual_squash == "tanh":
            mean = torch.tanh(mean)
        return mean * self.action_mask

    def _sample(self, mean: Tensor, noise: Tensor | None) -> Tensor:
        """mean + std * noise on the residual's dimensions; `noise` standard normal, a fresh draw if None."""
        noise = torch.randn_like(mean) if noise is None else noise
        return mean + self.actor_log_std.exp() * noise * self.action_mask

    def get_action_and_value(
        self,
        x: Tensor,
        a_base: Tensor,
        residual: Tensor | None = None,
        deterministic: bool = False,
        noise: Tensor | None = None,
    ) -> KORRActionValue:
        """`noise` (B, A), standard normal, is the sample's noise when given (e.g. held over a chunk);
        otherwise a fresh draw."""
        mean = self.residual_mean(x, a_base)
        # Argument validation costs more than the tiny MLPs around it; the inputs are ours.
        dist = Normal(mean, self.actor_log_std.exp().expand_as(mean), validate_args=False)
        if residual is None:
            # A sample is data, like `dist.sample()`: the log-prob's gradient must reach the mean.
            residual = mean if deterministic else self._sample(mean, noise).detach()
        mask = self.action_mask
        return KORRActionValue(
            residual=residual,
            log_prob=(dist.log_prob(residual) * mask).sum(dim=-1),
            entropy=(dist.entropy() * mask).sum(dim=-1),
            value=self.get_value(x, a_base),
            mean=mean,
        )

    def get_value(self, x: Tensor, a_base: Tensor | None = None) -> Tensor:
        """V(x), or V(x, a_base) with `critic_input="state_base_action"` (then `a_base` is required)."""
        if self.config.critic_input == "state_base_action":
            if a_base is None:
                raise ValueError("critic_input='state_base_action' needs the base action to give a value")
            x = torch.cat([x, a_base], dim=-1)
        return self.critic(x).squeeze(-1)

    def execution_residual(self, x: Tensor, a_base: Tensor, noise: Tensor | None = None) -> Tensor:
        """The residual of an executed step: the mean under `deterministic_eval`, else a sample (with
        `noise` when given)."""
        # Only the actor runs per executed step: no critic, no distribution object.
        mean = self.residual_mean(x, a_base)
        return mean if self.config.deterministic_eval else self._sample(mean, noise)

    def executed_action(self, a_base: Tensor, residual: Tensor) -> Tensor:
        return a_base + self.config.action_scale * residual

    def dynamics_loss(self, x: Tensor, a_exe: Tensor, x_next: Tensor, mask: Tensor | None = None) -> Tensor:
        return self.dynamics.loss(x, a_exe, x_next, mask)
