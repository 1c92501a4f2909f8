"""`lerobot-korr-train --algorithm=td3` from the command line: its fields parse with draccus (the demo list
too), and a short run on the real furniture env finishes, writes its metrics and a loadable checkpoint."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import draccus
import pytest
from rl_fixtures import make_tiny_base, tiny_policy_args

import lerobot_korr  # noqa: F401  (registers the furniture env and the korr policy)
from lerobot_korr.rl.config import KORRTrainConfig

REPO = Path(__file__).resolve().parents[1]


def test_td3_fields_parse_from_the_command_line():
    cfg = draccus.parse(
        KORRTrainConfig,
        args=[
            "--env.type=furniture",
            "--policy.type=korr",
            "--policy.base_policy_path=some/base",
            "--policy.residual_squash=tanh",
            "--algorithm=td3",
            "--td3.demo_datasets=[outputs/a,user/b]",
            "--td3.n_step=5",
            "--td3.online_ratio=0.25",
            "--td3.critic_layer_norm=false",
        ],
    )
    assert cfg.algorithm == "td3" and cfg.policy.residual_squash == "tanh"
    assert cfg.td3.demo_datasets == ["outputs/a", "user/b"]
    assert (cfg.td3.n_step, cfg.td3.online_ratio, cfg.td3.critic_layer_norm) == (5, 0.25, False)


@pytest.mark.parametrize("bad, named", [("--td3.n_step=0", r"td3\.n_step must be >= 1")])
def test_td3_invalid_fields_are_named(bad, named):
    import re

    # draccus wraps the dataclass's ValueError (as it does PPOConfig's); the cause names the field.
    with pytest.raises(Exception) as info:
        draccus.parse(KORRTrainConfig, args=["--env.type=furniture", bad])
    assert re.search(named, str(info.value.__cause__)), info.value.__cause__


def test_td3_run_on_the_furniture_env(tmp_path):
    base = make_tiny_base(tmp_path / "base")
    out = tmp_path / "run"
    command = [
        sys.executable,
        "-m",
        "lerobot_korr.scripts.train_ppo",
        *tiny_policy_args(base),
        "--policy.residual_squash=tanh",
        "--algorithm=td3",
        "--env.type=furniture",
        "--env.task=one_leg",
        "--env.randomness=low",
        "--env.episode_length=12",
        "--num_envs=2",
        "--num_workers=0",
        "--steps_per_iteration=10",
        "--num_iterations=2",
        "--torch_num_threads=1",
        "--td3.learning_starts=4",
        "--td3.critic_warmup_updates=2",
        "--td3.batch_size=16",
        "--td3.critic_hidden_size=32",
        "--td3.num_critics=2",
        "--td3.utd_ratio=0.5",
        "--td3.replay_capacity=200",
        "--eval.n_episodes=2",
        "--eval.freq=2",
        "--seed=3",
        f"--output_dir={out}",
    ]
    env = {**os.environ, "PYTHONPATH": str(REPO), "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    done = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [0, 1, 2]
    assert rows[-1]["td3/updates"] > 0 and rows[-1]["replay/online"] == 40
    saved = json.loads((out / "checkpoints" / "last" / "pretrained_model" / "config.json").read_text())
    assert saved["residual_squash"] == "tanh"
    train_cfg = json.loads(
        (out / "checkpoints" / "last" / "pretrained_model" / "train_config.json").read_text()
    )
    assert train_cfg["algorithm"] == "td3" and train_cfg["td3"]["n_step"] == 3
