"""lerobot-korr-eval: fixed-seed success with confidence intervals, for bases and korr saves alike."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from policy_fixtures import make_diffusion_base

from lerobot_korr.envs.configs import FurnitureEnvConfig
from lerobot_korr.rl.evaluation import (
    git_revision,
    paired_comparison,
    policy_fingerprint,
    pooled_record,
    wilson_interval,
)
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


def _record(seed: int, outcomes: list[bool], randomness: str = "low", cpu: str = "x") -> dict:
    return {
        "policy": "p",
        "task": "one_leg",
        "randomness": randomness,
        "disturbance": False,
        "successes": sum(outcomes),
        "episodes": len(outcomes),
        "seeds": [seed, seed + len(outcomes) - 1],
        "env_steps": 5 * len(outcomes),
        "wall_s": 2.0,
        "command": f"eval --seed={seed}",
        "git_revision": f"rev{seed}",
        "machine": {"cpu": cpu},
        "episode_success": outcomes,
        "episode_length": [5] * len(outcomes),
        "episode_return": [1.0 * o for o in outcomes],
    }


def test_pooled_record_joins_consecutive_chunks_and_refuses_others() -> None:
    pooled = pooled_record([_record(13, [False, True]), _record(10, [True, False, False])])
    assert (pooled["successes"], pooled["episodes"], pooled["seeds"]) == (2, 5, [10, 14])
    assert pooled["ci95"] == list(wilson_interval(2, 5))
    assert pooled["episode_success"] == [True, False, False, False, True]
    assert pooled["commands"] == ["eval --seed=10", "eval --seed=13"] and pooled["wall_s"] == 4.0
    assert pooled["machines"] == [{"cpu": "x"}]
    mixed = [_record(10, [True], cpu="a"), _record(11, [True], cpu="b"), _record(12, [False], cpu="a")]
    assert pooled_record(mixed)["machines"] == [{"cpu": "a"}, {"cpu": "b"}]
    with pytest.raises(ValueError, match="consecutive seeds"):
        pooled_record([_record(10, [True]), _record(12, [True])])
    with pytest.raises(ValueError, match="differ in randomness"):
        pooled_record([_record(10, [True]), _record(11, [True], randomness="med")])


def test_paired_comparison_counts_episodes_and_gives_the_exact_mcnemar_p() -> None:
    first = _record(10, [True, True, False, True, False, True, True, True])
    second = _record(10, [True, False, False, False, False, False, False, True])
    counts = paired_comparison(first, second)
    assert (counts["both"], counts["only_first"], counts["only_second"], counts["neither"]) == (2, 4, 0, 2)
    # 4 discordant episodes, all one way: p = 2 * (1/2)^4.
    assert counts["mcnemar_exact_p"] == pytest.approx(0.125)
    # Swapped, the counts swap and p stays; 1 against 1 (or none at all) gives p = 1.
    assert paired_comparison(second, first)["only_second"] == 4
    assert paired_comparison(second, first)["mcnemar_exact_p"] == pytest.approx(0.125)
    assert paired_comparison(_record(10, [True, False]), _record(10, [False, True]))["mcnemar_exact_p"] == 1.0
    assert paired_comparison(first, first)["mcnemar_exact_p"] == 1.0
    # 24 against 9 (a committed pair of records): sum_{i<=9} C(33, i) / 2^32.
    p = paired_comparison(_record(0, [True] * 24 + [False] * 9), _record(0, [False] * 24 + [True] * 9))
    assert p["mcnemar_exact_p"] == pytest.approx(0.013531, abs=1e-6)
    with pytest.raises(ValueError, match="differ in seeds"):
        paired_comparison(_record(10, [True]), _record(11, [True]))
    with pytest.raises(ValueError, match="differ in randomness"):
        paired_comparison(_record(10, [True]), _record(10, [True], randomness="med"))


def test_policy_fingerprint_changes_with_the_weights(tmp_path: Path) -> None:
    (tmp_path / "config.json").write_text("{}")
    (tmp_path / "model.safetensors").write_bytes(b"a")
    first = policy_fingerprint(tmp_path)
    assert policy_fingerprint(tmp_path) == first
    (tmp_path / "model.safetensors").write_bytes(b"b")
    assert policy_fingerprint(tmp_path) != first
    with pytest.raises(FileNotFoundError, match="config.json"):
        policy_fingerprint(tmp_path / "missing")


def test_git_revision_is_dirty_for_code_not_for_run_outputs(tmp_path: Path) -> None:
    import subprocess

    def git(*args: str) -> None:
        subprocess.run(["git", "-C", str(tmp_path), *args], check=True, capture_output=True)

    git("init", "-q")
    for name in ("code.py", "runs/r/metrics.jsonl", "results/x.json"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text("1")
    git("add", ".")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "c")
    clean = git_revision(tmp_path / "runs")
    assert clean and not clean.endswith("+dirty")
    (tmp_path / "runs" / "r" / "metrics.jsonl").write_text("2")  # a run growing, committed as it goes
    (tmp_path / "results" / "x.json").write_text("2")
    assert git_revision(tmp_path) == clean
    (tmp_path / "code.py").write_text("2")
    assert git_revision(tmp_path / "runs") == clean + "+dirty"
    assert git_revision(tmp_path.parent / "not-a-repo-here") == "unknown"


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
