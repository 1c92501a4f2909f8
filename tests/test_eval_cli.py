"""lerobot-korr-eval: fixed-seed success with confidence intervals, for bases and korr saves alike."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from policy_fixtures import make_diffusion_base

from lerobot_korr.envs.configs import FurnitureEnvConfig
from lerobot_korr.rl.evaluation import wilson_interval
from lerobot_korr.scripts.evaluate import EvalConfig, PolicyRef, evaluate_policy, load_policy


def test_wilson_interval_matches_worked_values() -> None:
    # Worked by hand with z = 1.96: 0/10 -> [0, 0.2775]; 5/10 -> [0.2366, 0.7634]; 10/10 -> [0.7225, 1].
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert wilson_interval(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)
    with pytest.raises(ValueError, match="at least one episode"):
        wilson_interval(0, 0)
    with pytest.raises(ValueError, match="within 0..3"):
        wilson_interval(4, 3)


def test_evaluates_a_plain_base_on_fixed_seeds(tmp_path: Path) -> None:
    base = make_diffusion_base(tmp_path / "base")
    cfg = EvalConfig(
        policy=PolicyRef(path=str(base)),
        env=FurnitureEnvConfig(task="reach"),
        seed=7,
        n_episodes=3,
        num_envs=2,
        num_workers=1,
    )
    first = evaluate_policy(cfg)
    assert first["episodes"] == 3 and first["seeds"] == [7, 9]
    assert len(first["episode_success"]) == 3 and all(1 <= n <= 40 for n in first["episode_length"])
    lo, hi = first["ci95"]
    assert lo <= first["success"] <= hi
    again = evaluate_policy(cfg)  # the same seeds give the same episodes
    assert again["episode_success"] == first["episode_success"]
    assert again["episode_length"] == first["episode_length"]
    json.dumps(first)  # the record is plain JSON


def test_refuses_bad_policies_clearly(tmp_path: Path) -> None:
    from lerobot_korr.rl.features import FeatureMismatchError

    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no config.json"):
        load_policy(str(tmp_path / "empty"))
    narrow = make_diffusion_base(tmp_path / "narrow", env_dim=14)
    cfg = EvalConfig(policy=PolicyRef(path=str(narrow)), env=FurnitureEnvConfig(task="reach"), n_episodes=1)
    with pytest.raises(FeatureMismatchError, match="environment_state.*shape"):
        evaluate_policy(cfg)
