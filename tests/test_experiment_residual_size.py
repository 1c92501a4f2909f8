"""experiments/residual_size.py: the residual's mean against its std, along the policy's own rollouts."""

import json

import pytest
from experiment_modules import load_experiment
from rl_fixtures import make_tiny_base


def test_an_unrefined_residual_has_size_zero(tmp_path):
    sizes = load_experiment("residual_size")
    base = make_tiny_base(tmp_path / "base")  # wrapped in a fresh korr: a zero-initialized residual
    out = tmp_path / "size.json"
    sizes.main(
        [f"--policies={base}", "--seed=5", "--n_episodes=2", "--env.episode_length=4", f"--output={out}"]
    )
    record = json.loads(out.read_text())
    (policy,) = record["policies"]
    assert policy["steps"] == 8 and record["seeds"] == [5, 6]
    assert policy["mean_over_std"] == {"pos": 0.0, "rot": 0.0, "grip": 0.0}
    assert policy["std"]["pos"] > 0


def test_bad_episode_count_is_refused(tmp_path):
    with pytest.raises(SystemExit):
        load_experiment("residual_size").main(
            ["--policies=x", "--n_episodes=0", f"--output={tmp_path / 'o'}"]
        )
