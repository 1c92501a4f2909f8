"""The learners `lerobot-korr-train --algorithm=...` builds, each in a module of its own (as LeRobot's
`lerobot/rl/algorithms/`): `ppo` (on-policy, ResiP's) and `td3` (off-policy, ResFiT's, with demos in its
replay). The trainer builds the one named once, at start; see `base.Algorithm` for what it provides."""

from __future__ import annotations

from lerobot_korr.rl.algorithms.base import Algorithm, episode_stats_row
from lerobot_korr.rl.algorithms.ppo import PPOAlgorithm
from lerobot_korr.rl.algorithms.td3 import TD3Algorithm
from lerobot_korr.rl.config import ALGORITHM_CHOICES

ALGORITHMS: dict[str, type[Algorithm]] = {cls.name: cls for cls in (PPOAlgorithm, TD3Algorithm)}
assert tuple(ALGORITHMS) == ALGORITHM_CHOICES, "config.ALGORITHM_CHOICES must list the learners here"


def algorithm_class(name: str) -> type[Algorithm]:
    """The learner `--algorithm=name` names."""
    if name not in ALGORITHMS:
        raise ValueError(f"algorithm must be one of {tuple(ALGORITHMS)}, got {name!r}")
    return ALGORITHMS[name]


__all__ = ["ALGORITHMS", "Algorithm", "PPOAlgorithm", "TD3Algorithm", "algorithm_class", "episode_stats_row"]
