"""experiments/resip_vs_korr.py end to end on a tiny base: two variants trained, an interrupted
budget extended by resuming, every policy evaluated in the four settings, the table, the JSON summary,
both plots and portable exported policies that load from a moved folder."""

import json
import shutil
import sys
from pathlib import Path

import pytest
from experiment_modules import load_experiment
from rl_fixtures import make_tiny_base

REPO = Path(__file__).resolve().parents[1]


def _run_in_process(command: list[str]) -> None:
    """The experiment's commands, run by their entry points in this process: a new interpreter per command
    (17 of them) would spend most of the test importing LeRobot."""
    from lerobot_korr.scripts import evaluate, prediction_error, train_ppo

    mains = {
        "lerobot-korr-train": train_ppo.main,
        "lerobot-korr-eval": evaluate.main,
        "lerobot-korr-prediction-error": prediction_error.main,
    }
    name = Path(command[0]).name
    saved = sys.argv
    sys.argv = [name, *command[1:]]
    try:
        assert mains[name]() == 0, command
    finally:
        sys.argv = saved


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_train_evaluate_report_on_a_tiny_base(tmp_path, monkeypatch):
    exp_mod = load_experiment("resip_vs_korr")
    monkeypatch.setattr(exp_mod, "_run", _run_in_process)
    monkeypatch.chdir(REPO)  # the commands name the config relative to the repository, as recorded
    base = make_tiny_base(tmp_path / "base")
    common = [
        f"--base={base}",
        f"--runs={tmp_path / 'runs'}",
        f"--results={tmp_path / 'results'}",
        f"--policies={tmp_path / 'policies'}",
        "--variants=resip,korr",
        "--num_envs=2",
        "--steps_per_iteration=10",
        "--n_episodes=2",
        "--prediction_episodes=2",
        "--horizon=3",
        "--env_flags=--env.episode_length=12 --num_workers=0",
        "--train_flags=--eval.freq=1 --eval.n_episodes=2 --ppo.update_epochs=2 --save_freq=1",
    ]
    exp_mod.main(["train", "--env_steps=20", *common])  # 1 iteration each
    runs = tmp_path / "runs"
    assert [exp_mod.trained_iterations(exp_mod.Experiment(runs=runs), v) for v in ("resip", "korr")] == [1, 1]
    exp_mod.main(["all", "--env_steps=40", *common])  # resumed to 2 iterations, then evaluated and reported
    exp = exp_mod.Experiment(runs=runs, results=tmp_path / "results")
    assert [exp_mod.trained_iterations(exp, v) for v in ("resip", "korr")] == [2, 2]

    results = tmp_path / "results"
    for name in ("base", "resip", "korr"):
        for level in ("low", "med"):
            for dist in ("wo", "w"):
                record = json.loads((results / "eval" / f"{name}_{level}_{dist}.json").read_text())
                assert record["episodes"] == 2 and record["seeds"] == [500000, 500001]
                assert record["disturbance"] == (dist == "w") and record["randomness"] == level
    table = (results / "tables.md").read_text()
    assert "| ResiP | 40 |" in table and "| KORR (free A) | 40 |" in table and "98.14" in table
    summary = json.loads((results / "summary.json").read_text())
    assert len(summary["evaluations"]) == 12
    assert summary["training"]["korr"]["iterations"] == 2 and summary["training"]["korr"]["wall_s"] > 0
    assert summary["training"]["korr"]["rss_mb_first_last"] is not None
    assert [m["dynamics"] for m in summary["prediction_error"]["models"]] == ["koopman"]
    for png in ("success_vs_env_steps.png", "prediction_error.png"):
        assert (results / png).read_bytes()[:4] == b"\x89PNG"

    # The exported policies are portable: moved with their base, they still load.
    from lerobot_korr.policy.modeling_korr import KORRPolicy

    moved = tmp_path / "elsewhere"
    shutil.copytree(tmp_path / "policies", moved / "policies")
    shutil.copytree(base, moved / "base")
    shutil.rmtree(base)
    loaded = KORRPolicy.from_pretrained(moved / "policies" / "korr")
    assert loaded.config.dynamics == "koopman"


def test_evaluate_base_alone_runs_only_the_base_commands(tmp_path, monkeypatch):
    """`evaluate --variants=base` (run beside training) evaluates the base in the four settings and no
    variant, even one whose best checkpoint exists; an unknown variant is refused by name."""
    exp_mod = load_experiment("resip_vs_korr")
    commands: list[list[str]] = []
    monkeypatch.setattr(exp_mod, "_run", commands.append)
    runs = tmp_path / "runs"
    (runs / "resip" / "best" / "pretrained_model").mkdir(parents=True)
    common = [f"--runs={runs}", f"--results={tmp_path / 'results'}", f"--base={tmp_path / 'base'}"]
    exp_mod.main(["evaluate", "--variants=base", *common])
    assert len(commands) == 4
    assert all(f"--policy.path={tmp_path / 'base'}" in c for c in commands)
    commands.clear()
    exp_mod.main(["evaluate", "--variants=resip", *common])
    best = runs / "resip" / "best" / "pretrained_model"
    assert len(commands) == 8 and sum(f"--policy.path={best}" in c for c in commands) == 4
    with pytest.raises(SystemExit):
        exp_mod.main(["evaluate", "--variants=resip,kor", *common])
