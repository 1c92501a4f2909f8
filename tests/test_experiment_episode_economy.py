"""experiments/episode_economy.py: the early-failure command keeps the reference's episodes, and the report
pairs the two records and counts the steps saved."""

import json

import pytest
from experiment_modules import load_experiment

economy = load_experiment("episode_economy")


def _record(lengths, wins, early_failure, command="lerobot-korr-eval --seed=5 --output=x.json"):
    return {
        "task": "one_leg", "randomness": "low", "disturbance": False, "seeds": [5, 5 + len(wins) - 1],
        "episodes": len(wins), "successes": sum(wins), "episode_success": wins, "episode_length": lengths,
        "early_failure": early_failure, "command": command, "git_revision": "abc",
        "machine": {"cpu": "test"}, "base_sampling": {},
    }  # fmt: skip


def test_the_command_is_the_reference_with_early_failure_on_and_its_own_output(tmp_path):
    reference = _record(
        [700], [False], False, "lerobot-korr-eval --seed=5 --env.early_failure=false --output=a.json"
    )
    argv = economy.on_command(reference, tmp_path / "on.json")
    assert argv[1:4] == ["-m", "lerobot_korr.scripts.evaluate", "--seed=5"]
    assert argv[-2:] == ["--env.early_failure=true", f"--output={tmp_path / 'on.json'}"]
    assert sum(a.startswith("--output=") for a in argv) == 1 and "--env.early_failure=false" not in argv


def test_report_pairs_the_episodes_and_counts_the_steps_saved(tmp_path):
    off = _record([400, 700, 700, 700], [True, False, False, True], False)
    on = _record([400, 700, 150, 700], [True, False, False, True], True)
    (tmp_path / "off.json").write_text(json.dumps(off))
    (tmp_path / "on.json").write_text(json.dumps(on))
    text = economy.report(tmp_path / "off.json", tmp_path / "on.json")
    assert "| off | 2/4 | 2500 | 1250 | 0 |" in text and "| on | 2/4 | 1950 | 975 | 1 |" in text
    assert "off only 0" in text and "env steps saved 550 (22.0%)" in text
    with pytest.raises(ValueError, match="early_failure on"):
        economy.report(tmp_path / "on.json", tmp_path / "off.json")
