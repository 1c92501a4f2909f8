"""`ppo_update` against values worked out by hand: advantage normalization, the KL early stop leaving the
epoch loop, gradient clipping per optimizer group, critic-only iterations.

The policy is a stub whose PPO quantities are linear in three scalars, so every gradient is a short sum:
log pi(residual | x) = w x0 + x1 (old log-probs are stored as 0, so the ratio is exp(w x0 + x1)),
V(x) = v x2, and the dynamics loss is the masked mean of (d - x_next0)^2.
"""

import math
from types import SimpleNamespace

import pytest
import torch
from torch import nn

from lerobot_korr.rl.buffer import RolloutBuffer
from lerobot_korr.rl.config import PPOConfig
from lerobot_korr.rl.update import make_optimizers, ppo_update


class LinearStub(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.w, self.v, self.d = (nn.Parameter(torch.zeros(())) for _ in range(3))

    def get_action_and_value(self, x, a_base, residual=None, deterministic=False):
        log_prob = self.w * x[:, 0] + x[:, 1]
        return SimpleNamespace(
            residual=residual, log_prob=log_prob, entropy=torch.zeros_like(log_prob), value=self.v * x[:, 2]
        )

    def dynamics_loss(self, x, a_exe, x_next, mask=None):
        per_row = (self.d - x_next[:, 0]) ** 2
        return (per_row * mask).sum() / mask.sum().clamp_min(1)

    def actor_parameters(self):
        return [self.w]

    def critic_parameters(self):
        return [self.v]

    def dynamics_parameters(self):
        return [self.d]


def _setup(x, advantages, returns, **ppo_overrides):
    """A one-step buffer of len(x) envs with the given states, advantages and value targets."""
    ppo = PPOConfig(**{"update_epochs": 1, "num_minibatches": 1, "target_kl": None, **ppo_overrides})
    cfg = SimpleNamespace(ppo=ppo)
    policy = LinearStub()
    n = len(x)
    buf = RolloutBuffer(1, n, state_dim=3, action_dim=1)
    zeros = torch.zeros(n)
    buf.add(
        torch.tensor(x), torch.zeros(n, 1), torch.zeros(n, 1), torch.zeros(n, 1), zeros, zeros, zeros, zeros
    )
    buf.finish(torch.zeros(n, 3), zeros, gamma=0.9, gae_lambda=0.9)
    buf.advantages = torch.tensor([advantages])
    buf.returns = torch.tensor([returns])
    return policy, buf, make_optimizers(policy, cfg), cfg


def _update(policy, buf, opt, cfg, **kwargs):
    return ppo_update(policy, buf, opt, cfg, torch.Generator().manual_seed(0), **kwargs)


@pytest.mark.parametrize("norm_adv", [True, False])
def test_advantages_are_normalized_over_the_minibatch(norm_adv):
    # Only row 0 has x0 = 1, so at w = 0 (ratio 1, unclipped) d(policy loss)/dw = -A_used[0] / 4.
    x = [[1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    policy, buf, opt, cfg = _setup(x, [1.0, 2.0, 3.0, 6.0], [0.0] * 4, norm_adv=norm_adv, dynamics_coef=0.0)
    stats = _update(policy, buf, opt, cfg)
    # Mean 3, unbiased std sqrt(14/3): A_used[0] = -2 / sqrt(14/3) = -0.92582.
    used = (1.0 - 3.0) / math.sqrt(14 / 3) if norm_adv else 1.0
    assert stats["grad_norm/actor"] == pytest.approx(abs(used) / 4, rel=1e-5)
    # The loss is -mean(A_used * ratio): 0 for normalized advantages, -3 for the raw ones.
    assert stats["loss/policy"] == pytest.approx(0.0 if norm_adv else -3.0, abs=1e-6)


def _steady_push(update_epochs: int, target_kl: float):
    # Every row: x0 = 1, A = 1 (raw), so each epoch's one step moves w by lr = 0.1 (Adam's first steps on a
    # constant gradient are lr * g / |g|).
    return _setup(
        [[1.0, 0.0, 0.0]] * 4,
        [1.0] * 4,
        [0.0] * 4,
        norm_adv=False,
        dynamics_coef=0.0,
        lr_actor=0.1,
        update_epochs=update_epochs,
        target_kl=target_kl,
    )


def test_kl_early_stop_leaves_the_epoch_loop():
    # The KL before epoch e's step is exp(w) - 1 - w with w = 0.1 e: 0, 0.00517, 0.02140; with target 0.01
    # the loop ends after epoch 2 (3 of 10 epochs).
    policy, buf, opt, cfg = _steady_push(update_epochs=10, target_kl=0.01)
    stats = _update(policy, buf, opt, cfg)
    assert stats["ppo/epochs"] == 3
    assert opt.critic.state[policy.v]["step"].item() == 3  # no step after the stop
    kls = [math.exp(w) - 1 - w for w in (0.0, 0.1, 0.2)]
    assert stats["ppo/approx_kl"] == pytest.approx(sum(kls) / 3, rel=1e-3)

    # A target above every epoch's KL runs all epochs.
    assert _update(*_steady_push(update_epochs=4, target_kl=1.0))["ppo/epochs"] == 4


def test_gradients_are_clipped_per_optimizer_group():
    # Actor: d/dw = -mean(A x0) = -10. Critic: d/dv of mean((v x2 - R)^2) at v = 0 is -2 mean(R x2) = -0.5.
    x = [[1.0, 0.0, 1.0]] * 2
    policy, buf, opt, cfg = _setup(x, [10.0, 10.0], [0.25, 0.25], norm_adv=False, dynamics_coef=0.0)
    stats = _update(policy, buf, opt, cfg)
    assert stats["grad_norm/actor"] == pytest.approx(10.0) and stats["grad_norm/critic"] == pytest.approx(0.5)
    # Adam's first moment after one step is (1 - beta1) g of the clipped gradient: the actor's was scaled to
    # norm 1, the critic's (under the limit) kept. One joint clip would have scaled the critic's by 1/10.01.
    assert opt.actor.state[policy.w]["exp_avg"].item() == pytest.approx(-0.1, rel=1e-5)
    assert opt.critic.state[policy.v]["exp_avg"].item() == pytest.approx(-0.05, rel=1e-5)


def test_critic_only_iteration_moves_the_critic_alone():
    x = [[1.0, 0.0, 1.0]] * 2
    policy, buf, opt, cfg = _setup(x, [10.0, 10.0], [0.25, 0.25], norm_adv=False, dynamics_coef=1.0)
    buf.x_next[..., 0] = 2.0  # the dynamics loss (d - 2)^2 pulls d up, through the actor's optimizer
    stats = _update(policy, buf, opt, cfg, train_actor=False)
    assert policy.w.item() == 0.0 and policy.d.item() == 0.0 and not opt.actor.state
    assert policy.v.item() == pytest.approx(cfg.ppo.lr_critic, rel=1e-3)  # one Adam step up the gradient
    # The actor's gradient is still measured: |(-10, d/dd = 2 (0 - 2) = -4)| = sqrt(116).
    assert stats["grad_norm/actor"] == pytest.approx(math.sqrt(116), rel=1e-5)
    assert stats["loss/dynamics"] == pytest.approx(4.0)

    stats = _update(policy, buf, opt, cfg, train_actor=True)
    assert policy.w.item() > 0 and policy.d.item() > 0


def test_dynamics_loss_is_a_mean_over_within_episode_transitions():
    x = [[0.0, 0.0, 0.0]] * 4
    policy, buf, opt, cfg = _setup(x, [0.0] * 4, [0.0] * 4, dynamics_coef=1.0)
    buf.x_next[0, :, 0] = torch.tensor([1.0, 2.0, 3.0, 100.0])
    buf.dynamics_mask[0] = torch.tensor([1.0, 1.0, 1.0, 0.0])  # env 3's episode ended: not a transition
    stats = _update(policy, buf, opt, cfg)
    assert stats["loss/dynamics"] == pytest.approx((1 + 4 + 9) / 3)
    # d/dd = mean over the 3 kept rows of 2 (d - x_next0) = -4 at d = 0; the actor group is (w, d).
    assert stats["grad_norm/actor"] == pytest.approx(4.0)


class ScaledLift(nn.Module):
    """z = c * x, z' = c * (x + a): `imagine` is exact for x' = x + a, and scale-free errors ignore c."""

    def __init__(self, scale: float, offset: float = 0.0) -> None:
        super().__init__()
        self.scale = nn.Parameter(torch.tensor(scale))
        self.offset = offset

    def imagine(self, x, a):
        return self.scale * (x + a + self.offset)

    def encode(self, x):
        return self.scale * x


def _transitions(n: int = 64):
    gen = torch.Generator().manual_seed(0)
    buf = RolloutBuffer(1, n, state_dim=3, action_dim=3)
    buf.x = torch.randn(1, n, 3, generator=gen)
    buf.a_exe = torch.randn(1, n, 3, generator=gen)
    buf.x_next = buf.x + buf.a_exe
    buf.dynamics_mask = torch.ones(1, n)
    return buf


def test_dynamics_relative_error_is_scale_free_and_masked():
    from lerobot_korr.rl.update import dynamics_relative_error

    buf = _transitions()
    exact = SimpleNamespace(dynamics=ScaledLift(1.0))
    assert dynamics_relative_error(exact, buf) == pytest.approx(0.0, abs=1e-12)
    # A constant offset of 0.5 in every dim: the error is 0.25, whatever the lift's scale does to it.
    small, large = (
        SimpleNamespace(dynamics=ScaledLift(0.1, 0.5)),
        SimpleNamespace(dynamics=ScaledLift(10.0, 0.5)),
    )
    variance = float(buf.x_next.reshape(-1, 3).var(dim=0, unbiased=False).mean())
    assert dynamics_relative_error(small, buf) == pytest.approx(0.25 / variance, rel=1e-5)
    assert dynamics_relative_error(large, buf) == pytest.approx(0.25 / variance, rel=1e-5)
    # A transition across a reset is not one: its error counts nowhere.
    buf.x_next[0, 0] += 100.0
    buf.dynamics_mask[0, 0] = 0.0
    kept = buf.x_next[0, 1:]
    assert dynamics_relative_error(exact, buf) == pytest.approx(0.0, abs=1e-12)
    assert dynamics_relative_error(small, buf) == pytest.approx(
        0.25 / float(kept.var(dim=0, unbiased=False).mean()), rel=1e-5
    )
