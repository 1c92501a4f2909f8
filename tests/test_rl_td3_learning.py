"""Learning test of the off-policy learner (slow, run in CI separately): the broken `reach` base of
`test_rl_learning.py` (an ACT fitted to 100 expert demonstrations, then moved 8 mm sideways, ~3% success),
corrected by TD3 with those same demonstrations in its replay, relabelled with the broken base's own
actions (ResFiT's setting: the demos show the corrected action beside the base's).

Measured on the loaded 2-core VM (4 runs of 20-30 iterations, 32 envs x 40 steps each, 7-9 min a run):
the deterministic success on the 32 fixed evaluation seeds went from the broken base's 3.1% to a best of
12.5-15.6%, the stochastic training episodes to ~25%. PPO's test reaches ~50% in 40 iterations: here the
actor saturates the tanh in its first few hundred updates (its critic, a few thousand updates old, still
extrapolates that a larger residual is better), then recovers slowly; ResFiT's actor learning rate (1e-6)
avoids that at the price of the 10^5-10^6 steps its runs take. So the bar is modest: a best evaluation at
least 2 episodes in 32 above the broken base's.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from test_rl_learning import broken_base  # noqa: F401  (the module-scoped fixture: base and its demos)

MIN_GAIN = 2 / 32


def _config(broken: Path, output_dir: Path):
    from lerobot_korr.envs.configs import FurnitureEnvConfig
    from lerobot_korr.policy.configuration_korr import KORRConfig
    from lerobot_korr.rl.config import KORRTrainConfig, RLEvalConfig, TD3Config

    demos = broken.parent / "reach_demos"  # the fixture's dataset, next to the base it fitted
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
            # As the PPO test: half a std of the base's action, so the tanh residual can undo the offset.
            action_scale=0.5,
            residual_squash="tanh",
        ),
        algorithm="td3",
        td3=TD3Config(
            demo_datasets=[str(demos)],
            # A short run: a shorter critic warm-up and a faster actor than ResFiT's 300k-step runs.
            learning_starts=1280,
            critic_warmup_updates=1500,
            lr_actor=1e-4,
            lr_critic=3e-4,
            utd_ratio=0.25,
            exploration_std_start=0.1,
            exploration_std_end=0.1,
        ),
        eval=RLEvalConfig(freq=5, n_episodes=32, at_start=True),
        output_dir=output_dir,
        num_envs=32,
        num_workers=2,
        steps_per_iteration=40,
        num_iterations=30,
        save_freq=10,
        seed=0,
        torch_num_threads=1,
    )


@pytest.mark.slow
def test_td3_with_demos_lifts_a_broken_base(tmp_path, broken_base):  # noqa: F811
    from lerobot_korr.rl.trainer import train

    torch.set_num_threads(1)
    run = tmp_path / "run"
    result = train(_config(broken_base, run))
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    evals = [(r["iteration"], r["eval/success_rate"]) for r in rows if r.get("eval/success_rate") is not None]
    print("eval success by iteration:", evals)
    assert evals[0][0] == 0  # the residual's mean is 0 there: the broken base alone
    assert result.best_success >= evals[0][1] + MIN_GAIN, evals
    best = json.loads((run / "best" / "eval_info.json").read_text())
    assert best["eval/success_rate"] == result.best_success and best["iteration"] > 0
