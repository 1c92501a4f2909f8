"""Learning test (slow, run in CI separately): a deliberately broken base that the residual learns to correct.

The base is a small ACT policy fitted in ~40 s to 100 scripted-expert demonstrations of the short `reach`
task (bring the gripper within 1 cm of a point above a socket, 40-step episodes); it succeeds ~50% of the
time. It is then broken by moving every action it outputs 8 mm sideways (its post-processor's action
statistics are shifted), which makes it miss the 1 cm target (~3% success). PPO refinement with the KORR
residual (Koopman dynamics, the paper's defaults except the residual scale) must bring the deterministic
success rate on the fixed evaluation seeds well above the broken base's within ~3 minutes of PPO on 2 CPU
cores (measured: 3% -> 50% after 20 iterations, i.e. back to the unbroken base's ~50%). With 16 envs per
iteration instead of 32 the same budget reached only ~20-30%: the sparse-reward gradient needs the batch.
The same run over two trainer processes (16 envs each, launched with torchrun) must learn as well: in
one run of both (loaded 2-core VM, 15 min together) one process went 3% -> 44% by iteration 40 and two
processes 3% -> 47% from iteration 20 on.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from rl_fixtures import free_port, shift_base_actions, train_act_base

OFFSET = [0.0, 0.008, 0.0]  # metres, in the action's (x, y, z) end-effector target
ITERATIONS = 40
MIN_GAIN = 0.25  # absolute success-rate gain of the best evaluation over the broken base


@pytest.fixture(scope="module")
def broken_base(tmp_path_factory) -> Path:
    """The reach base fitted to 100 expert demonstrations, then broken by the action offset."""
    tmp = tmp_path_factory.mktemp("learning")
    dataset = tmp / "reach_demos"
    collected = subprocess.run(
        [
            str(Path(sys.executable).parent / "lerobot-korr-collect"),
            "--task=reach",
            "--randomness=low",
            "--num_episodes=100",
            "--repo_id=local/reach_low",
            f"--root={dataset}",
            "--num_workers=2",
        ],
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert collected.returncode == 0, collected.stderr[-3000:]
    torch.set_num_threads(1)
    base = train_act_base(dataset, "local/reach_low", tmp / "act_base", steps=3000)
    return shift_base_actions(base, tmp / "broken_base", OFFSET)


def _config(broken: Path, output_dir: Path, num_workers: int = 2):
    from lerobot_korr.envs.configs import FurnitureEnvConfig
    from lerobot_korr.policy.configuration_korr import KORRConfig
    from lerobot_korr.rl.config import KORRTrainConfig, PPOConfig, RLEvalConfig

    return KORRTrainConfig(
        env=FurnitureEnvConfig(task="reach", randomness="low"),
        policy=KORRConfig(
            device="cpu",
            base_policy_path=str(broken),
            dynamics="koopman",
            obs_lift_dim=64,
            lift_hidden_dims=(128,),
            actor_hidden_size=128,
            critic_hidden_size=128,
            # The base's action std is ~3.5 cm in y (actions are mean/std normalized): a residual unit of
            # 0.5 std undoes the offset with a ~0.5-unit mean shift, and the exploration noise (e^-1 units,
            # ~6 mm) can still stumble into the 1 cm target, which the sparse reward needs.
            action_scale=0.5,
        ),
        ppo=PPOConfig(
            update_epochs=10,
            num_minibatches=4,
            warmup_iterations_actor=2,
            warmup_iterations_critic=2,
        ),
        eval=RLEvalConfig(freq=5, n_episodes=32, at_start=True),
        output_dir=output_dir,
        num_envs=32,
        num_workers=num_workers,
        steps_per_iteration=40,
        num_iterations=ITERATIONS,
        save_freq=10,
        seed=0,
    )


def _check_learned(run: Path, best_success: float) -> None:
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    evals = [(r["iteration"], r["eval/success_rate"]) for r in rows if r.get("eval/success_rate") is not None]
    broken_success = evals[0][1]  # iteration 0: the residual's mean is 0, i.e. the broken base alone
    print("eval success by iteration:", evals)
    assert evals[0][0] == 0
    assert best_success >= broken_success + MIN_GAIN, evals
    best_info = json.loads((run / "best" / "eval_info.json").read_text())
    assert best_info["eval/success_rate"] == best_success and best_info["iteration"] > 0


@pytest.mark.slow
def test_residual_corrects_a_broken_base(tmp_path, broken_base):
    from lerobot_korr.rl.trainer import train

    torch.set_num_threads(1)
    result = train(_config(broken_base, tmp_path / "run"))
    _check_learned(tmp_path / "run", result.best_success)


@pytest.mark.slow
def test_two_processes_correct_it_as_well(tmp_path, broken_base):
    """The same run over two trainer processes (torchrun, gloo on 127.0.0.1), 16 envs and one core each."""
    cfg = _config(broken_base, tmp_path / "run", num_workers=1)
    cfg.save(tmp_path / "train_config.json")
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--nproc_per_node=2",
            "--master_addr=127.0.0.1",
            f"--master_port={free_port()}",
            "-m",
            "lerobot_korr.scripts.train_ppo",
            f"--config_path={tmp_path / 'train_config.json'}",
        ],
        env={**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1"},
        capture_output=True,
        text=True,
        timeout=1800,
    )
    assert done.returncode == 0, done.stderr[-4000:]
    best = json.loads((tmp_path / "run" / "best" / "eval_info.json").read_text())["eval/success_rate"]
    _check_learned(tmp_path / "run", best)
