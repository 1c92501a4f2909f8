"""Online refinement of a `korr` residual around a frozen base policy: PPO (Algorithm 1 of the paper) or
the off-policy TD3 with demonstrations in its replay.

`lerobot_korr.scripts.train_ppo` is the command line (`lerobot-korr-train`); `trainer.train` runs the loop;
`algorithms/` holds the learners (`--algorithm=ppo|td3`); the other modules are their parts, each usable and
tested on its own.
"""

from lerobot_korr.rl.config import KORRTrainConfig, PPOConfig, RLEvalConfig, TD3Config
from lerobot_korr.rl.ppo import PPOLossTerms, compute_gae, ppo_losses

__all__ = [
    "KORRTrainConfig",
    "PPOConfig",
    "PPOLossTerms",
    "RLEvalConfig",
    "TD3Config",
    "compute_gae",
    "ppo_losses",
]
