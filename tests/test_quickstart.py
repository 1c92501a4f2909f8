"""`lerobot-korr-quickstart`, the README's main job: the budget and evaluation plan it gives the trainer, a
whole run end to end with a tiny random base on `reach` (the command line), continuing it, and a missing
base."""

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest
from rl_fixtures import make_tiny_base

from lerobot_korr.scripts.quickstart import QuickstartConfig, QuickstartError, quickstart, train_config

REPO = Path(__file__).resolve().parents[1]

TINY_REACH = """
env: {type: furniture, task: reach, randomness: low, episode_length: 10}
policy:
  type: korr
  device: cpu
  obs_lift_dim: 16
  lift_hidden_dims: [32]
  actor_hidden_size: 32
  critic_hidden_size: 32
ppo: {update_epochs: 2, num_minibatches: 2, warmup_iterations_actor: 1, warmup_iterations_critic: 1}
eval: {n_episodes: 2, freq: 10, at_start: true, with_disturbance: true}
num_envs: 2
num_workers: 0
steps_per_iteration: 10
num_iterations: 50
save_freq: 1
"""


@pytest.fixture(scope="module")
def base_dir(tmp_path_factory) -> Path:
    return make_tiny_base(tmp_path_factory.mktemp("quickstart_base") / "diffusion")


def _run(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, "-m", "lerobot_korr.scripts.quickstart", *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_budget_becomes_whole_iterations_with_spaced_clean_evaluations(tmp_path, base_dir):
    cfg = QuickstartConfig(base_policy_path=str(base_dir), output_dir=str(tmp_path / "qs"))
    train_cfg, path, full_env_steps = train_config(cfg, base_dir)
    assert path == REPO / "configs" / "train" / "korr_one_leg_low.yaml"
    # one_leg: 16 envs x 700 steps = 11,200 env steps an iteration; 33,600 is 3 iterations.
    assert train_cfg.num_iterations == 3
    assert train_cfg.eval.n_episodes == cfg.eval_episodes == 16
    assert train_cfg.eval.freq == 3 and not train_cfg.eval.at_start and not train_cfg.eval.with_disturbance
    assert train_cfg.policy.base_policy_path == str(base_dir) and not train_cfg.resume
    assert train_cfg.output_dir == tmp_path / "qs" / "train"
    assert full_env_steps == 500 * 16 * 700
    # Overrides of the file, 0 workers (envs in the trainer process) included.
    overridden, *_ = train_config(
        QuickstartConfig(**{**cfg.__dict__, "num_envs": 8, "num_workers": 0}), base_dir
    )
    assert (overridden.num_envs, overridden.num_workers, overridden.num_iterations) == (8, 0, 6)
    # --overlap reaches the training run where it can run there (PPO, 2 env workers), and only then.
    assert not train_cfg.overlap
    for workers, expected in ((2, True), (1, False)):
        asked = QuickstartConfig(**{**cfg.__dict__, "overlap": True, "num_workers": workers})
        assert train_config(asked, base_dir)[0].overlap is expected

    (tmp_path / "qs" / "train").mkdir(parents=True)
    (tmp_path / "qs" / "train" / "stray.txt").write_text("not a run")
    with pytest.raises(QuickstartError, match="holds no checkpoint to continue from"):
        train_config(cfg, base_dir)


def test_quickstart_end_to_end_then_continued(tmp_path, base_dir, caplog):
    config = tmp_path / "tiny_reach.yaml"
    config.write_text(TINY_REACH)
    out = tmp_path / "qs"
    args = (
        f"--base_policy_path={base_dir}",
        f"--train_config={config}",
        "--env_steps=40",
        "--eval_episodes=3",
        "--eval_num_envs=2",
        f"--output_dir={out}",
    )
    done = _run(*args)
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads((out / "quickstart.json").read_text())
    # 2 envs x 10 steps an iteration: 40 env steps are 2 iterations, evaluated after each.
    assert summary["training"]["iterations"] == 2 and summary["training"]["env_steps"] == 40
    for name in ("base", "refined"):
        assert summary[name]["episodes"] == 3
        assert 0 <= summary[name]["successes"] <= 3
        assert summary[name]["success_rate"] == pytest.approx(summary[name]["successes"] / 3)
    assert summary["eval_seeds"] == [2_000_000, 2_000_002]
    assert (out / "train" / "best" / "pretrained_model" / "model.safetensors").is_file()
    assert (out / "train" / "training_curve.png").is_file()
    assert summary["refined"]["training_iteration"] in (1, 2)
    assert [json.loads(line)["iteration"] for line in (out / "train" / "metrics.jsonl").open()] == [1, 2]
    printed = done.stdout
    base, refined = summary["base"], summary["refined"]
    assert (
        f"({base['successes']}/3 episodes)" in printed and f"({refined['successes']}/3 episodes)" in printed
    )
    assert "train/best/pretrained_model" in printed and "training_curve.png" in printed
    assert f"lerobot-korr-train --config_path={config}" in printed
    assert "Traceback" not in done.stderr

    # Again with a larger budget (in-process, to skip a second start-up): it continues the same training
    # run from its last checkpoint.
    caplog.set_level(logging.INFO)
    cfg = QuickstartConfig(
        base_policy_path=str(base_dir),
        train_config=str(config),
        env_steps=60,
        eval_episodes=3,
        eval_num_envs=2,
        output_dir=str(out),
    )
    more = quickstart(cfg)
    assert "Continuing the training run" in caplog.text
    assert [json.loads(line)["iteration"] for line in (out / "train" / "metrics.jsonl").open()] == [1, 2, 3]
    assert more["training"]["env_steps"] == 60 and more["base"] == summary["base"]
    assert json.loads((out / "quickstart.json").read_text()) == more


def test_missing_base_is_refused_naming_the_path(tmp_path):
    missing = tmp_path / "policies" / "dp_one_leg_low"
    cfg = QuickstartConfig(base_policy_path=str(missing), output_dir=str(tmp_path / "qs"))
    with pytest.raises(QuickstartError, match=f"No base policy at {missing}: .* pass --base_policy_path="):
        quickstart(cfg)
    assert not (tmp_path / "qs").exists()
    missing.mkdir(parents=True)
    with pytest.raises(QuickstartError, match="is not a LeRobot checkpoint directory"):
        quickstart(cfg)
