"""experiments/ppo_signal.py: the critic diagnostics against hand-worked values, and the whole script on
the point-env stand-in (two rollouts of a fresh run)."""

import json

import numpy as np
import pytest
from experiment_modules import load_experiment
from rl_fixtures import make_point_env, make_tiny_base, train_config

signal = load_experiment("ppo_signal")


def test_roc_auc_counts_ordered_pairs_and_half_ties():
    scores = np.array([0.9, 0.5, 0.5, 0.1])
    labels = np.array([True, True, False, False])
    # Pairs (positive, negative): (0.9, 0.5) > , (0.9, 0.1) >, (0.5, 0.5) tie, (0.5, 0.1) > -> 3.5 / 4.
    assert signal.roc_auc(scores, labels) == pytest.approx(0.875)
    assert np.isnan(signal.roc_auc(scores, np.ones(4, dtype=bool)))


def test_auc_interval_is_narrow_with_many_episodes_and_wide_with_few():
    rng = np.random.default_rng(3)
    labels = rng.random(400) < 0.3
    scores = labels + rng.normal(0.0, 1.0, 400)  # an informative but noisy score, AUC ~0.76
    low, high = signal.auc_interval(scores, labels)
    assert low < signal.roc_auc(scores, labels) < high and high - low < 0.15
    few_low, few_high = signal.auc_interval(scores[:24], labels[:24])
    assert few_high - few_low > 2 * (high - low)
    assert np.isnan(signal.auc_interval(scores, np.zeros(400, dtype=bool))).all()


def test_episode_outcomes_follow_each_column():
    done = np.array([[0, 0], [1, 0], [0, 0], [0, 1]], dtype=bool)
    success = np.array([[0, 0], [1, 0], [0, 0], [0, 0]], dtype=bool)
    end, won = signal.episode_outcomes(done, success)
    assert end[:, 0].tolist() == [1, 1, 4, 4] and won[:, 0].tolist() == [True, True, False, False]
    assert end[:, 1].tolist() == [3, 3, 3, 3] and not won[:, 1].any()


def test_explained_variance_targets_the_rewards_paid_on_finished_episodes():
    # One env: an episode of 3 steps with shaped rewards (0.5, 0, 1) ending at t = 2, then one still
    # running at the rollout's end (its rows have no known return and are left out).
    reward = np.array([[0.5], [0.0], [1.0], [0.3], [0.3]])
    done = np.array([[False], [False], [True], [False], [False]])
    gamma = 0.5
    returns = np.array([0.5 + 0.5 * (0.0 + 0.5 * 1.0), 0.0 + 0.5 * 1.0, 1.0])  # 0.75, 0.5, 1
    exact = np.concatenate([returns, [7.0, -7.0]])[:, None]
    ev, rows = signal.explained_variance_of_returns(exact, reward, done, gamma)
    assert rows == 3 and ev == pytest.approx(1.0)
    # A constant Q at the returns' mean explains none of their variance.
    ev, _ = signal.explained_variance_of_returns(np.full((5, 1), returns.mean()), reward, done, gamma)
    assert ev == pytest.approx(0.0)
    # No finished episode: no target.
    ev, rows = signal.explained_variance_of_returns(exact, reward, np.zeros_like(done), gamma)
    assert rows == 0 and np.isnan(ev)


def test_critic_diagnostics_on_a_critic_that_knows_the_returns():
    gamma, steps = 0.9, 301
    done = np.zeros((steps, 2), dtype=bool)
    success = np.zeros((steps, 2), dtype=bool)
    done[-1] = True
    success[-1, 0] = True  # env 0 wins at the last step, env 1 is cut at the cap
    reward = success.astype(float) * 2.0  # a normalized reward of scale 2
    t = np.arange(steps)
    values = np.stack([2.0 * gamma ** (steps - 1 - t), np.zeros(steps)], axis=1)
    out = signal.critic_diagnostics(values, done, success, reward, gamma)
    assert out["explained_variance_mc"] == pytest.approx(1.0)
    assert out["success_reward_scale"] == 2.0
    auc_100 = out["auc_of_value_for_success"]["100"]
    assert (auc_100["auc"], auc_100["episodes"], auc_100["winners"]) == (1.0, 2, 1)
    assert auc_100["interval_95"] == [1.0, 1.0]  # every draw with both outcomes ranks them right
    flipped = signal.critic_diagnostics(values[:, ::-1].copy(), done, success, reward, gamma)
    assert flipped["auc_of_value_for_success"]["200"]["auc"] == 0.0
    assert flipped["explained_variance_mc"] < 0


def test_returns_to_go_stop_at_each_episode_end():
    reward = np.array([[0.0, 1.0], [1.0, 0.0], [0.0, 0.0], [2.0, 1.0]])
    done = np.array([[0.0, 1.0], [1.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    expected = np.array([[0.5, 1.0], [1.0, 0.25], [1.0, 0.5], [2.0, 1.0]])
    np.testing.assert_allclose(signal.returns_to_go(reward, done, 0.5), expected)


def test_the_script_on_two_rollouts_of_a_fresh_run(tmp_path):
    cfg = train_config(tmp_path, make_tiny_base(tmp_path / "base"), env={"episode_length": 6})
    cfg.validate()
    cfg.output_dir = tmp_path / "unused"
    config_file = tmp_path / "train_config.json"
    cfg.save(config_file)
    record = signal.ppo_signal(config_file, rollouts=3, make_env=make_point_env)
    for key in ("gradient_cosines", "gradient_cosines_critic_free"):
        assert len(record[key]) == 3 and all(-1 <= c <= 1 for c in record[key]), key
    assert len(record["critic"]) == 3 and record["rows_per_rollout"] == 32
    json.dumps(record)
