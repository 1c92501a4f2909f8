"""An exponential moving average of a model's weights, as diffusion policies are usually evaluated.

Chi et al.'s diffusion policy evaluates the EMA of its weights, with the decay warming up as
`1 - (1 + step) ** -power` (capped at `max_decay`), so early averages do not drag in the random
initialization. LeRobot 0.6.1's trainer keeps no EMA; on a CPU budget of a few epochs the averaged
weights act much more steadily than the last iterate.
"""

from __future__ import annotations

import copy

import torch
from torch import nn


class EMA:
    def __init__(self, model: nn.Module, power: float = 0.75, max_decay: float = 0.9999) -> None:
        if not 0 < power:
            raise ValueError(f"EMA power must be positive, got {power}")
        if not 0 <= max_decay < 1:
            raise ValueError(f"EMA max_decay must be in [0, 1), got {max_decay}")
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.power, self.max_decay = power, max_decay
        self.step = 0

    def decay(self) -> float:
        return min(self.max_decay, 1.0 - (1.0 + self.step) ** -self.power)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        decay = self.decay()
        for averaged, current in zip(self.model.parameters(), model.parameters(), strict=True):
            averaged.lerp_(current.detach(), 1.0 - decay)
        for averaged, current in zip(self.model.buffers(), model.buffers(), strict=True):
            averaged.copy_(current)
        self.step += 1
