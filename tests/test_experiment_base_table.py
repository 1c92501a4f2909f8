"""experiments/base_table.py: chunk records merge into one cell per setting with its Wilson interval, a
setting without records says so, and `run` skips the chunks that exist."""

import json

import pytest
from experiment_modules import load_experiment, policy_folder


def _record(seed: int, n: int, k: int) -> dict:
    return {
        "episodes": n,
        "successes": k,
        "seeds": [seed, seed + n - 1],
        "policy": "policies/dp_one_leg_low",
        "git_revision": "abc",
        "command": f"lerobot-korr-eval --seed={seed}",
    }


def test_chunks_merge_into_one_cell_and_existing_chunks_are_skipped(tmp_path, monkeypatch):
    table = load_experiment("base_table")
    (tmp_path / "low_wo_200000.json").write_text(json.dumps(_record(200000, 24, 3)))
    (tmp_path / "low_wo_200024.json").write_text(json.dumps(_record(200024, 24, 1)))
    text = table.report(tmp_path)
    from lerobot_korr.rl.evaluation import wilson_interval

    lo, hi = wilson_interval(4, 48)
    assert f"| low w/o | {100 * 4 / 48:.1f} [{100 * lo:.1f}, {100 * hi:.1f}] | 48 of 200 | 47.97 |" in text
    assert "| med w/ | — | 0 of 100 | — |" in text
    summary = json.loads((tmp_path / "summary.json").read_text())["settings"]
    assert summary == [
        {
            "randomness": "low",
            "disturbance": False,
            "successes": 4,
            "episodes": 48,
            "planned_episodes": 200,
            "success": 4 / 48,
            "ci95": [lo, hi],
            "seeds": [200000, 200047],
            "policy": "policies/dp_one_leg_low",
            "git_revisions": ["abc"],
            "commands": ["lerobot-korr-eval --seed=200000", "lerobot-korr-eval --seed=200024"],
        }
    ]

    ran = []
    monkeypatch.setattr(
        table.subprocess, "run", lambda cmd, cwd: ran.append(cmd) or type("R", (), {"returncode": 0})
    )
    policy = policy_folder(tmp_path / "policy", b"weights", '{"type": "diffusion"}')
    table.run(str(policy), tmp_path, 24, [("low", False, 72)])
    assert [c[5] for c in ran] == ["--seed=200048"] and ran[0][6] == "--n_episodes=24"


def test_run_refuses_chunks_of_another_policy(tmp_path, monkeypatch):
    """The chunks measure one policy: a changed config or weights stops `run` before anything runs."""
    table = load_experiment("base_table")
    policy = policy_folder(tmp_path / "policy", b"weights", '{"num_inference_steps": null}')
    out = tmp_path / "out"
    out.mkdir()
    ran = []
    monkeypatch.setattr(
        table.subprocess, "run", lambda cmd, cwd: ran.append(cmd) or type("R", (), {"returncode": 0})
    )
    table.run(str(policy), out, 24, [("low", False, 24)])
    assert len(ran) == 1
    (out / "low_wo_200000.json").write_text(json.dumps(_record(200000, 24, 1)))
    (policy / "config.json").write_text('{"num_inference_steps": 16}')
    with pytest.raises(SystemExit, match="chunks of another policy"):
        table.run(str(policy), out, 24, [("low", False, 48)])
    assert len(ran) == 1 and (out / "low_wo_200000.json").exists()
    (policy / "config.json").write_text('{"num_inference_steps": null}')
    table.run(str(policy), out, 24, [("low", False, 48)])
    assert [c[5] for c in ran] == ["--seed=200000", "--seed=200024"]
