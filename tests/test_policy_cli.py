"""`korr` through LeRobot's own entry points, each in a fresh subprocess: plugin discovery,
`lerobot-train --policy.type=korr` (offline dynamics warm start) and `lerobot-eval --policy.path=...`."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from policy_fixtures import make_diffusion_base, make_synthetic_dataset

REPO_ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _env(tmp_path: Path) -> dict[str, str]:
    return {
        **os.environ,
        "HF_HUB_OFFLINE": "1",
        "HF_HOME": str(tmp_path / "hf_home"),
        "HF_LEROBOT_HOME": str(tmp_path / "lerobot_home"),
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
        "WANDB_MODE": "disabled",
    }


def _cli(name: str) -> str:
    path = BIN / name
    if not path.exists():
        path = Path(shutil.which(name) or name)
    return str(path)


def _run(
    cmd: list[str], tmp_path: Path, timeout: int = 300, cwd: Path | None = None
) -> subprocess.CompletedProcess:
    result = subprocess.run(
        cmd, env=_env(tmp_path), capture_output=True, text=True, timeout=timeout, cwd=cwd or tmp_path
    )
    assert result.returncode == 0, f"{cmd[0]} failed:\n{result.stdout[-3000:]}\n{result.stderr[-6000:]}"
    return result


def test_plugin_discovery_in_a_fresh_process(tmp_path):
    code = (
        "from lerobot.utils.import_utils import register_third_party_plugins\n"
        "from lerobot.configs import PreTrainedConfig\n"
        "assert 'korr' not in PreTrainedConfig.get_known_choices()\n"
        "register_third_party_plugins()\n"
        "from lerobot.policies.factory import get_policy_class, make_policy_config\n"
        "cls = get_policy_class('korr')\n"
        "cfg = make_policy_config('korr', base_policy_path='x', device='cpu')\n"
        "from lerobot.policies.factory import _make_processors_from_policy_config as mk\n"
        "pre, post = mk(cfg)\n"
        "print(cls.__module__, cls.__name__, type(cfg).__name__, pre.name, post.name)\n"
    )
    result = _run([sys.executable, "-c", code], tmp_path)
    assert result.stdout.split() == [
        "lerobot_korr.policy.modeling_korr",
        "KORRPolicy",
        "KORRConfig",
        "policy_preprocessor",
        "policy_postprocessor",
    ]


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> dict[str, Path]:
    """A tiny diffusion base, a tiny expert dataset, and a few `lerobot-train --policy.type=korr` steps."""
    work = tmp_path_factory.mktemp("korr_cli")
    base = make_diffusion_base(work / "base")
    make_synthetic_dataset(work / "dataset", episodes=2, length=16)
    out = work / "train"
    result = _run(
        [
            _cli("lerobot-train"),
            f"--config_path={REPO_ROOT / 'configs' / 'policy' / 'korr.yaml'}",
            f"--policy.base_policy_path={base}",
            "--policy.obs_lift_dim=64",
            "--policy.device=cpu",
            "--dataset.repo_id=local/korr_synthetic",
            f"--dataset.root={work / 'dataset'}",
            "--steps=4",
            "--batch_size=8",
            "--log_freq=1",
            "--save_freq=4",
            "--num_workers=0",
            "--wandb.enable=false",
            f"--output_dir={out}",
        ],
        work,
    )
    return {"work": work, "base": base, "out": out, "log": result.stdout + result.stderr}


def test_lerobot_train_warm_starts_the_dynamics(trained):
    losses = [float(m) for m in re.findall(r"dynamics_loss:([0-9.eE+-]+)", trained["log"])]
    assert len(losses) == 4, trained["log"][-2000:]
    assert losses[-1] < losses[0]
    checkpoint = trained["out"] / "checkpoints" / "last" / "pretrained_model"
    names = {p.name for p in checkpoint.iterdir()}
    assert {
        "config.json",
        "model.safetensors",
        "policy_preprocessor.json",
        "policy_postprocessor.json",
    } <= names
    config = json.loads((checkpoint / "config.json").read_text())
    # The base is recorded relative to the checkpoint (train/checkpoints/000004/pretrained_model -> base).
    assert config["type"] == "korr" and config["base_policy_path"] == "../../../../base"
    assert (checkpoint / config["base_policy_path"]).resolve() == trained["base"].resolve()
    assert config["obs_lift_dim"] == 64

    from lerobot_korr.policy.modeling_korr import KORRPolicy

    policy = KORRPolicy.from_pretrained(checkpoint)
    # The saved dynamics fit the demonstrations better than the initialization did at the first step.
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    frames = {"observation.state": [0.0, 0.1], "observation.environment_state": [0.0, 0.1], "action": [0.0]}
    dataset = LeRobotDataset(
        "local/korr_synthetic", root=trained["work"] / "dataset", delta_timestamps=frames
    )
    batch = next(iter(torch.utils.data.DataLoader(dataset, batch_size=len(dataset))))
    with torch.no_grad():
        loss, info = policy.forward(batch)
    assert info["valid_transitions"] == len(dataset) - 2  # one episode end per episode
    assert loss.item() < losses[0]
    # Offline training has no residual loss: the actor head keeps its zero initialization.
    assert torch.count_nonzero(policy.actor_mean[-1].weight) == 0


def test_lerobot_eval_runs_two_episodes_on_the_furniture_env(trained):
    checkpoint = trained["out"] / "checkpoints" / "last" / "pretrained_model"
    out = trained["work"] / "eval"
    _run(
        [
            _cli("lerobot-eval"),
            f"--policy.path={checkpoint}",
            "--policy.device=cpu",
            "--env.type=furniture",
            "--env.task=one_leg",
            "--env.randomness=low",
            "--env.disturbance=false",
            "--env.episode_length=12",
            "--eval.n_episodes=2",
            "--eval.batch_size=2",
            "--eval.use_async_envs=false",
            f"--output_dir={out}",
        ],
        trained["work"],
    )
    info = json.loads((out / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 2
    assert len(info["per_task"][0]["metrics"]["successes"]) == 2


def test_lerobot_eval_of_a_moved_checkpoint_from_another_working_directory(trained, tmp_path):
    """A checkpoint and its base copied elsewhere together evaluate there, the originals out of reach."""
    clone = tmp_path / "clone"
    shutil.copytree(trained["base"], clone / "base")
    shutil.copytree(trained["out"] / "checkpoints", clone / "train" / "checkpoints", symlinks=True)
    away = trained["base"].with_name("base_out_of_reach")
    trained["base"].rename(away)
    try:
        _run(
            [
                _cli("lerobot-eval"),
                "--policy.path=train/checkpoints/last/pretrained_model",
                "--policy.device=cpu",
                "--env.type=furniture",
                "--env.task=one_leg",
                "--env.episode_length=4",
                "--eval.n_episodes=1",
                "--eval.batch_size=1",
                "--eval.use_async_envs=false",
                f"--output_dir={tmp_path / 'eval'}",
            ],
            tmp_path,
            cwd=clone,
        )
    finally:
        away.rename(trained["base"])
    assert json.loads((tmp_path / "eval" / "eval_info.json").read_text())["overall"]["n_episodes"] == 1


@pytest.mark.slow
def test_lerobot_train_continues_from_a_korr_checkpoint(trained):
    """`--policy.path=<korr checkpoint>`: LeRobot reloads the korr processors with its overrides."""
    checkpoint = trained["out"] / "checkpoints" / "last" / "pretrained_model"
    out = trained["work"] / "train_more"
    result = _run(
        [
            _cli("lerobot-train"),
            f"--policy.path={checkpoint}",
            "--policy.device=cpu",
            "--dataset.repo_id=local/korr_synthetic",
            f"--dataset.root={trained['work'] / 'dataset'}",
            "--steps=2",
            "--batch_size=8",
            "--log_freq=1",
            "--save_freq=2",
            "--num_workers=0",
            "--wandb.enable=false",
            f"--output_dir={out}",
        ],
        trained["work"],
    )
    assert len(re.findall(r"dynamics_loss:", result.stdout + result.stderr)) == 2
    assert (out / "checkpoints" / "last" / "pretrained_model" / "model.safetensors").is_file()
