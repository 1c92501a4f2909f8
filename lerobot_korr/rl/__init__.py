"""Online PPO refinement of a `korr` residual around a frozen base policy (Algorithm 1 of the paper).

`lerobot_korr.scripts.train_ppo` is the command line (`lerobot-korr-train`); `trainer.train` runs the loop;
the other modules are its parts, each usable and tested on its own.
"""

from lerobot_korr.rl.config import KORRTrainConfig, PPOConfig, RLEvalConfig
from lerobot_korr.rl.ppo import PPOLossTerms, compute_gae, ppo_losses

__all__ = [
    "KORRTrainConfig",
    "PPOConfig",
    "PPOLossTerms",
    "RLEvalConfig",
    "compute_gae",
    "ppo_losses",
]
