"""experiments/exploration_noise.py: records pooled per setting, existing ones skipped, bad dims refused."""

from __future__ import annotations

import json

import pytest
from experiment_modules import load_experiment

noise = load_experiment("exploration_noise")


def _record(log_std, dims, seed, successes, episodes=4, name=None):
    return {
        "name": name,
        "log_std": log_std,
        "dims": dims,
        "action_scale": 0.1,
        "seeds": [seed, seed + episodes - 1],
        "episodes": episodes,
        "successes": successes,
        "wall_s": 1.0,
    }


def test_run_skips_existing_records_and_report_pools_each_setting(tmp_path, monkeypatch):
    calls = []

    def fake_measure(base, log_std, dims, seed, episodes, num_envs, flags, name):
        assert flags == [] and name is None
        calls.append((log_std, dims, seed))
        return _record(log_std, None if log_std is None else dims, seed, successes=1 if log_std else 3)

    monkeypatch.setattr(noise, "measure", fake_measure)
    args = ["run", f"--out={tmp_path}", "--episodes=4"]
    noise.main([*args, "--log_std=-1,-3", "--dims=pos,rot", "--seed=10"])
    noise.main([*args, "--log_std=-1", "--dims=pos", "--seed=10"])  # exists: not measured again
    noise.main([*args, "--log_std=-1", "--dims=pos", "--seed=20"])
    noise.main([*args, "--deterministic", "--seed=10"])
    assert len(calls) == 6 and calls.count((-1.0, "pos", 10)) == 1
    assert json.loads(noise.record_path(tmp_path, -1.0, "pos", 20, 4).read_text())["seeds"] == [20, 23]

    table = noise.report(tmp_path)
    rows = [line for line in table.splitlines() if line.startswith("| ") and "---" not in line][1:]
    assert rows[0].startswith("| committed base, per-step noise | mean (the base) | 0 | 3/4 |")
    assert "| sampled, log std -1, pos | 0.0368 | 2/8 |" in table  # two seed ranges pooled
    assert "| sampled, log std -3, rot | 0.0050 | 1/4 |" in table
    assert len(rows) == 5


def test_a_named_setting_passes_its_flags_and_keeps_its_own_records(tmp_path, monkeypatch):
    seen = []

    def fake_measure(base, log_std, dims, seed, episodes, num_envs, flags, name):
        seen.append((log_std, flags, name))
        return _record(log_std, None if log_std is None else dims, seed, successes=2, name=name)

    monkeypatch.setattr(noise, "measure", fake_measure)
    args = ["run", f"--out={tmp_path}", "--episodes=4", "--seed=10"]
    noise.main([*args, "--deterministic"])
    flags = ["--set=--policy.exploration_noise=chunk", "--set=--policy.base_initial_noise=zero"]
    noise.main([*args, "--deterministic", "--name=det", *flags])  # not the unnamed record: measured
    noise.main([*args, "--log_std=-3", "--name=det", *flags])
    assert seen[1] == (None, ["--policy.exploration_noise=chunk", "--policy.base_initial_noise=zero"], "det")
    assert len(seen) == 3 and noise.record_path(tmp_path, None, "all", 10, 4, "det").exists()
    table = noise.report(tmp_path)
    assert "| det | mean (the base) | 0 | 2/4 |" in table and "| det | sampled, log std -3, all |" in table


def test_flags_without_a_name_are_refused(tmp_path, capsys):
    with pytest.raises(SystemExit):
        noise.main(["run", f"--out={tmp_path}", "--set=--policy.exploration_noise=chunk"])
    assert "--set needs --name" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_unknown_dimensions_are_refused(tmp_path, capsys):
    with pytest.raises(SystemExit):
        noise.main(["run", f"--out={tmp_path}", "--dims=pos,wrist"])
    assert "unknown --dims ['wrist']" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
