"""Initial randomness and disturbance levels, after the paper's Table 6 and ResiP's placement ranges."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RandomnessLevel:
    name: str
    placement_pos: float  # m, uniform +- on each part's x and y
    placement_yaw: float  # rad, uniform +- on each part's heading
    fixture_offset: float  # m, uniform +- on the fixture's x and y (max_obstacle_offset)
    joint_noise: float  # rad, uniform +- on each arm joint (franka_joint_rand_lim_deg)
    max_force: float  # N, disturbance force on each part after each action (max_force_magnitude)
    max_torque: float  # N*m, disturbance torque (max_torque_magnitude)


LEVELS: dict[str, RandomnessLevel] = {
    "low": RandomnessLevel("low", 0.015, np.radians(15), 0.02, np.radians(5), 0.2, 0.007),
    "med": RandomnessLevel("med", 0.05, np.radians(45), 0.04, np.radians(10), 0.5, 0.01),
    "high": RandomnessLevel("high", 0.08, np.radians(90), 0.06, np.radians(13), 0.75, 0.015),
}


def get_level(name: str) -> RandomnessLevel:
    if name not in LEVELS:
        raise ValueError(f"Unknown randomness level {name!r}; valid levels: {', '.join(LEVELS)}")
    return LEVELS[name]


def random_force_torque(rng: np.random.Generator, level: RandomnessLevel, n: int) -> np.ndarray:
    """(n, 6) random forces and torques: uniform directions, magnitudes uniform up to the level's maxima."""
    directions = rng.normal(size=(n, 2, 3))
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    magnitudes = (
        rng.uniform(0.0, 1.0, size=(n, 2, 1)) * np.array([level.max_force, level.max_torque])[:, None]
    )
    return (directions * magnitudes).reshape(n, 6)
