"""Multi-step prediction error (the paper's Fig. 4b): the k-step chaining is indexed right, an exact model
scores zero at every horizon while a wrong one grows with k, rollouts are recorded per episode, and
`lerobot-korr-prediction-error` writes its record and plot and refuses a policy without dynamics."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from rl_fixtures import PointEnvConfig, PointVecEnv, make_tiny_base

from lerobot_korr.policy.koopman import KoopmanDynamics, MLPDynamics
from lerobot_korr.rl.prediction import Trajectory, TrajectoryRecorder, multistep_errors


class LinearSystem(torch.nn.Module):
    """x' = A x + B a in the state itself (encode is the identity)."""

    def __init__(self, a: torch.Tensor, b: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("a", a)
        self.register_buffer("b", b)

    def encode(self, x):
        return x

    def step_encoded(self, x, action):
        return x @ self.a.T + action @ self.b.T


def _linear_trajectories(system: LinearSystem, n: int = 3, length: int = 30) -> list[Trajectory]:
    gen = torch.Generator().manual_seed(0)
    out = []
    for _ in range(n):
        x = [torch.randn(4, generator=gen)]
        actions = torch.randn(length, 2, generator=gen)
        for t in range(length - 1):
            x.append(system.step_encoded(x[-1][None], actions[t][None])[0])
        out.append(Trajectory(torch.stack(x), actions))
    return out


def test_an_exploding_model_stays_finite_at_horizon_20():
    # A spectral radius of 16 (the free A's at N(0, 1) init) multiplies the error by 256 a step.
    truth = LinearSystem(torch.eye(4) * 0.9, torch.ones(4, 2) * 0.1)
    exploding = LinearSystem(torch.eye(4) * 16.0, torch.ones(4, 2) * 0.1)
    errors = multistep_errors(exploding, _linear_trajectories(truth), horizon=20)
    assert np.all(np.isfinite(errors["relative_mse"]))
    assert errors["mse"][0, 19] > 1e40 * errors["mse"][0, 0]


def test_an_exact_model_scores_zero_and_a_wrong_one_grows_with_the_horizon():
    a = torch.tensor([[0.9, 0.1, 0, 0], [0, 0.9, 0.1, 0], [0, 0, 0.9, 0.1], [0, 0, 0, 0.9]])
    b = torch.ones(4, 2) * 0.1
    truth = LinearSystem(a, b)
    trajectories = _linear_trajectories(truth)
    exact = multistep_errors(truth, trajectories, horizon=10)
    assert exact["mse"].shape == (3, 10) and np.all(exact["mse"] < 1e-10)
    wrong = multistep_errors(LinearSystem(a * 1.05, b), trajectories, horizon=10)
    curve = wrong["mse"].mean(axis=0)
    assert np.all(np.diff(curve) > 0) and curve[0] > 1e-6
    pooled = torch.cat([t.states for t in trajectories])
    np.testing.assert_allclose(
        wrong["relative_mse"], wrong["mse"] / pooled.var(dim=0, unbiased=False).mean().item()
    )


@pytest.mark.parametrize("model", ["koopman", "mlp"])
def test_chained_predictions_match_a_step_by_step_loop(model):
    torch.manual_seed(0)
    dynamics = (
        KoopmanDynamics(6, 2, lift_dim=5, hidden_dims=(8,), init_std=0.3)
        if model == "koopman"
        else MLPDynamics(6, 2, 8)
    )
    traj = Trajectory(torch.randn(9, 6), torch.randn(9, 2))
    horizon = 3
    got = multistep_errors(dynamics, [traj], horizon)["mse"][0]
    with torch.no_grad():
        targets = dynamics.encode(traj.states)
        expected = []
        for k in range(1, horizon + 1):
            errors = []
            for t in range(9 - horizon):
                z = targets[t : t + 1]
                for j in range(k):
                    z = dynamics.step_encoded(z, traj.actions[t + j : t + j + 1])
                errors.append((z - targets[t + k]).pow(2).mean().item())
            expected.append(np.mean(errors))
    np.testing.assert_allclose(got, expected, rtol=1e-5)


def test_too_short_rollouts_and_bad_horizon_are_refused():
    traj = Trajectory(torch.zeros(5, 3), torch.zeros(5, 1))
    truth = LinearSystem(torch.eye(3), torch.zeros(3, 1))
    with pytest.raises(ValueError, match="no rollout has more than 5 steps \\(the longest has 5\\)"):
        multistep_errors(truth, [traj], horizon=5)
    with pytest.raises(ValueError, match="horizon must be at least 1"):
        multistep_errors(truth, [traj], horizon=0)


def test_recorder_keeps_each_counted_episode_in_seed_order(tmp_path):
    from lerobot_korr.policy.configuration_korr import KORRConfig
    from lerobot_korr.policy.modeling_korr import KORRPolicy
    from lerobot_korr.rl.rollout import evaluate

    base = make_tiny_base(tmp_path / "base")
    policy = KORRPolicy(KORRConfig(base_policy_path=str(base), device="cpu", obs_lift_dim=8)).eval()
    recorder = TrajectoryRecorder()
    env = PointVecEnv(PointEnvConfig(episode_length=6), 2)
    stats = evaluate(policy, env, 2, n_episodes=3, seed=0, device="cpu", max_steps=6, on_step=recorder)
    trajectories = recorder.trajectories()
    assert [t.states.shape[0] for t in trajectories] == stats.lengths
    assert all(t.actions.shape == (t.states.shape[0], 10) for t in trajectories)


def test_cli_writes_record_and_plot_and_refuses_resip(tmp_path, monkeypatch, caplog):
    from lerobot_korr.policy.configuration_korr import KORRConfig
    from lerobot_korr.policy.modeling_korr import KORRPolicy
    from lerobot_korr.scripts import prediction_error

    base = make_tiny_base(tmp_path / "base")
    saves = {}
    for dynamics in ("koopman", "mlp", "none"):
        cfg = KORRConfig(base_policy_path=str(base), device="cpu", dynamics=dynamics, obs_lift_dim=8)
        saves[dynamics] = tmp_path / dynamics
        KORRPolicy(cfg).save_pretrained(saves[dynamics])
    common = [
        "--env.task=one_leg",
        "--env.episode_length=10",
        "--n_episodes=2",
        "--num_envs=2",
        "--num_workers=0",
    ]
    out, plot = tmp_path / "pe.json", tmp_path / "pe.png"
    argv = [
        f"--policies=[{saves['koopman']},{saves['mlp']}]",
        "--horizon=4",
        f"--output={out}",
        f"--plot={plot}",
    ]
    monkeypatch.setattr(sys, "argv", ["lerobot-korr-prediction-error", *argv, *common])
    assert prediction_error.main() == 0
    record = json.loads(out.read_text())
    assert [m["dynamics"] for m in record["models"]] == ["koopman", "mlp"]
    assert record["rollout_lengths"] == [10, 10] and record["seeds"] == [300000, 300001]
    for model in record["models"]:
        assert len(model["relative_mse_mean"]) == 4 and all(v >= 0 for v in model["mse_mean"])
        assert model["rollouts_used"] == 2
    assert Path(plot).read_bytes()[:4] == b"\x89PNG"

    monkeypatch.setattr(sys, "argv", ["x", f"--policies=[{saves['none']}]", *common])
    assert prediction_error.main() == 1
    assert "has no dynamics model (dynamics='none')" in caplog.text
