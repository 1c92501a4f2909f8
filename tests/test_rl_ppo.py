"""GAE, the clipped PPO objective, the learning-rate schedule and reward normalization against hand-computed
small cases."""

import math

import pytest
import torch

from lerobot_korr.rl.normalize import RewardNormalizer, RunningMeanStd
from lerobot_korr.rl.ppo import (
    compute_gae,
    explained_variance,
    moments,
    normalize_advantages,
    ppo_losses,
    warmup_cosine_factor,
)


def test_gae_matches_hand_computation_with_episode_end():
    # One env, 3 steps; the episode ends after step 1, so step 1 does not bootstrap from step 2.
    rewards = torch.tensor([[1.0], [0.0], [2.0]])
    values = torch.tensor([[0.5], [1.0], [1.5]])
    dones = torch.tensor([[0.0], [1.0], [0.0]])
    adv, ret = compute_gae(rewards, values, dones, torch.tensor([2.0]), gamma=0.9, gae_lambda=0.8)
    # t=2: 2 + 0.9*2.0 - 1.5 = 2.3
    # t=1: 0 - 1.0 = -1.0 (done: no bootstrap, no trace)
    # t=0: delta = 1 + 0.9*1.0 - 0.5 = 1.4; A = 1.4 + 0.9*0.8*(-1.0) = 0.68
    assert adv.flatten().tolist() == pytest.approx([0.68, -1.0, 2.3])
    assert ret.flatten().tolist() == pytest.approx([1.18, 0.0, 3.8])


def test_gae_lambda_one_is_discounted_return_minus_value():
    rewards = torch.tensor([[0.0, 1.0], [0.0, 0.0], [1.0, 0.0]])
    values = torch.tensor([[0.2, 0.1], [0.3, 0.4], [0.6, 0.5]])
    dones = torch.tensor([[0.0, 0.0], [0.0, 1.0], [1.0, 0.0]])
    next_value = torch.tensor([9.0, 3.0])
    adv, ret = compute_gae(rewards, values, dones, next_value, gamma=0.5, gae_lambda=1.0)
    # env 0: episode ends at t=2, return from t=0: 0 + 0.5*0 + 0.25*1 = 0.25 (next_value unused)
    # env 1: episode ends at t=1: G0 = 1 + 0.5*0 = 1; t=2 starts a new episode: G2 = 0 + 0.5*3 = 1.5
    assert ret[:, 0].tolist() == pytest.approx([0.25, 0.5, 1.0])
    assert ret[:, 1].tolist() == pytest.approx([1.0, 0.0, 1.5])
    assert torch.allclose(adv, ret - values)


def test_gae_lambda_zero_is_one_step_td():
    rewards = torch.tensor([[1.0], [1.0]])
    values = torch.tensor([[2.0], [3.0]])
    dones = torch.zeros(2, 1)
    adv, _ = compute_gae(rewards, values, dones, torch.tensor([4.0]), gamma=0.5, gae_lambda=0.0)
    assert adv.flatten().tolist() == pytest.approx([1 + 0.5 * 3 - 2, 1 + 0.5 * 4 - 3])


def test_gae_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="share a"):
        compute_gae(torch.zeros(3, 2), torch.zeros(3, 1), torch.zeros(3, 2), torch.zeros(2), 0.9, 0.9)
    with pytest.raises(ValueError, match="next_value"):
        compute_gae(torch.zeros(3, 2), torch.zeros(3, 2), torch.zeros(3, 2), torch.zeros(3), 0.9, 0.9)


def test_clipped_objective_matches_hand_computation():
    new_log_prob = torch.tensor([math.log(1.5), math.log(0.5)], requires_grad=True)
    old_log_prob = torch.zeros(2)
    advantages = torch.tensor([1.0, -1.0])
    terms = ppo_losses(
        new_log_prob,
        old_log_prob,
        advantages,
        new_value=torch.tensor([1.0, 2.0]),
        returns=torch.tensor([0.0, 4.0]),
        entropy=torch.tensor([1.0, 3.0]),
        clip_coef=0.2,
        vf_coef=0.5,
        ent_coef=0.1,
    )
    # ratio 1.5 with A=+1: min(1.5, 1.2) -> 1.2; ratio 0.5 with A=-1: min(-0.5, -0.8) -> -0.8.
    assert terms.policy_loss.item() == pytest.approx(-(1.2 - 0.8) / 2)
    assert terms.value_loss.item() == pytest.approx((1.0 + 4.0) / 2)
    assert terms.entropy.item() == pytest.approx(2.0)
    assert terms.total.item() == pytest.approx(-0.2 + 0.5 * 2.5 - 0.1 * 2.0)
    expected_kl = ((0.5 - math.log(1.5)) + (-0.5 - math.log(0.5))) / 2
    assert terms.approx_kl.item() == pytest.approx(expected_kl, rel=1e-5)
    assert terms.clip_fraction.item() == 1.0
    # Both samples sit on the clipped side of the objective: no policy gradient flows.
    terms.policy_loss.backward()
    assert torch.equal(new_log_prob.grad, torch.zeros(2))


def test_unclipped_sample_gets_the_plain_policy_gradient():
    new_log_prob = torch.tensor([math.log(1.1), math.log(1.5)], requires_grad=True)
    terms = ppo_losses(
        new_log_prob,
        torch.zeros(2),
        torch.tensor([2.0, -1.0]),
        new_value=torch.zeros(2),
        returns=torch.zeros(2),
        entropy=torch.zeros(2),
        clip_coef=0.2,
        vf_coef=1.0,
        ent_coef=0.0,
    )
    terms.policy_loss.backward()
    # Sample 0 (ratio 1.1, inside the trust region): d/dlogp of -A*r/N = -2*1.1/2. Sample 1 (ratio 1.5, A<0):
    # the unclipped term is the larger loss and keeps its gradient: -(-1)*1.5/2.
    assert new_log_prob.grad.tolist() == pytest.approx([-1.1, 0.75])
    assert terms.clip_fraction.item() == 0.5


def test_clipped_value_loss():
    terms = ppo_losses(
        torch.zeros(1),
        torch.zeros(1),
        torch.zeros(1),
        new_value=torch.tensor([2.0]),
        returns=torch.tensor([3.0]),
        entropy=torch.zeros(1),
        clip_coef=0.2,
        vf_coef=1.0,
        ent_coef=0.0,
        old_value=torch.tensor([1.0]),
        clip_vloss=True,
    )
    # max((2-3)^2, (1.2-3)^2)
    assert terms.value_loss.item() == pytest.approx(3.24)


def test_advantage_normalization():
    adv = normalize_advantages(torch.tensor([1.0, 2.0, 3.0, 6.0]))
    assert adv.mean().item() == pytest.approx(0.0, abs=1e-6)
    assert adv.std().item() == pytest.approx(1.0, rel=1e-5)
    assert normalize_advantages(torch.tensor([5.0])).tolist() == [0.0]


def test_advantage_normalization_with_the_statistics_of_the_whole_minibatch():
    # Two ranks hold [1, 2] and [3, 6] of one minibatch: with the summed moments each normalizes its rows
    # with the minibatch's mean 3 and std sqrt(14/3), as one process holding all four would.
    parts = [torch.tensor([1.0, 2.0]), torch.tensor([3.0, 6.0])]
    summed = moments(parts[0]) + moments(parts[1])
    assert summed.tolist() == [4.0, 12.0, 50.0]
    std = math.sqrt(14 / 3)
    together = torch.cat([normalize_advantages(p, summed_moments=summed) for p in parts])
    assert together.tolist() == pytest.approx([(a - 3) / std for a in (1, 2, 3, 6)], rel=1e-6)
    assert torch.allclose(together, normalize_advantages(torch.cat(parts)))


def test_explained_variance():
    target = torch.tensor([1.0, 2.0, 3.0])
    assert explained_variance(target, target) == pytest.approx(1.0)
    assert explained_variance(torch.full((3,), 2.0), target) == pytest.approx(0.0)
    assert math.isnan(explained_variance(target, torch.ones(3)))
    # Summing each rank's moments gives the variances of the whole buffer.
    predicted, target = torch.tensor([0.5, 2.0, 2.0, 5.0]), torch.tensor([1.0, 2.0, 3.0, 6.0])
    other_rank = torch.cat([moments(target[2:]), moments(target[2:] - predicted[2:])])
    share = explained_variance(predicted[:2], target[:2], sum_over_ranks=lambda m: m + other_rank)
    # Var[target] = 14/3; residuals (0.5, 0, 1, 1) have mean 0.625 and variance 0.229167.
    assert share == pytest.approx(1 - 0.6875 / 3 / (14 / 3)) == explained_variance(predicted, target)


def test_warmup_then_cosine():
    factors = [warmup_cosine_factor(i, warmup=2, total=6, min_ratio=0.1) for i in range(6)]
    assert factors[0] == pytest.approx(1 / 3)
    assert factors[1] == pytest.approx(2 / 3)
    assert factors[2] == pytest.approx(1.0)
    # Cosine from 1 (iteration 2) towards 0.1 (reached at iteration 6, just after the last one).
    assert factors[4] == pytest.approx(0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * 0.5)))
    assert all(a > b for a, b in zip(factors[2:], factors[3:], strict=False))
    assert factors[-1] > 0.1
    assert warmup_cosine_factor(0, warmup=0, total=1, min_ratio=0.0) == pytest.approx(1.0)


def test_running_mean_std_matches_batch_statistics():
    data = torch.randn(1000, generator=torch.Generator().manual_seed(0)) * 3 + 2
    stats = RunningMeanStd(epsilon=0.0)
    for chunk in data.split(37):
        stats.update(chunk)
    assert stats.mean.item() == pytest.approx(data.double().mean().item(), rel=1e-9)
    assert stats.var.item() == pytest.approx(data.double().var(unbiased=False).item(), rel=1e-9)


def test_reward_normalizer_scales_by_return_std_and_resets_at_done():
    norm = RewardNormalizer(num_envs=2, gamma=0.5, clip=100.0, enabled=True)
    out = norm(torch.tensor([1.0, 0.0]), torch.tensor([True, False]))
    assert out[1].item() == 0.0
    assert out[0].item() == pytest.approx(1.0 / math.sqrt(norm.stats.var.item() + 1e-8))
    assert norm.returns.tolist() == [0.0, 0.0]  # env 0 was reset after its done
    state = norm.state_dict()
    other = RewardNormalizer(num_envs=2, gamma=0.5, clip=100.0, enabled=True)
    other.load_state_dict(state)
    r = torch.tensor([0.3, 0.7])
    assert torch.equal(norm(r, torch.zeros(2)), other(r, torch.zeros(2)))
    with pytest.raises(ValueError, match="for 2 envs"):
        RewardNormalizer(num_envs=3, gamma=0.5, clip=1.0, enabled=True).load_state_dict(state)


def test_reward_normalizer_disabled_is_identity():
    norm = RewardNormalizer(num_envs=2, gamma=0.99, clip=1.0, enabled=False)
    r = torch.tensor([5.0, -3.0])
    assert torch.equal(norm(r, torch.zeros(2)), r)
