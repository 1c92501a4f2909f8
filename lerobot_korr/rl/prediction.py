"""Multi-step prediction error of a refined policy's dynamics model (the paper's Fig. 4b).

On held-out rollouts, each model predicts k = 1..H steps ahead from every state, chaining its own
one-step prediction with the actions that were actually executed: the Koopman model as z_{t+k} =
A^k g(x_t) + sum_j A^(k-1-j) B a_{t+j}, compared with g(x_{t+k}); the MLP model by feeding its predicted
state back in, compared with x_{t+k}. The two live in different spaces (the lifted latent and the
normalized state), so besides the raw MSE each error is also divided by the variance of that model's
targets over the rollouts: 1.0 is as bad as always predicting the mean, and that ratio is what is
comparable across models.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor


@dataclass
class Trajectory:
    """One episode's normalized states x_0..x_{T-1} and executed actions a_0..a_{T-1} (a_t led to x_{t+1})."""

    states: Tensor
    actions: Tensor


class TrajectoryRecorder:
    """An `on_step` callback for `rollout.evaluate` that keeps every counted episode's states and actions."""

    def __init__(self) -> None:
        self._steps: dict[int, list[tuple[Tensor, Tensor]]] = {}

    def __call__(self, episodes: np.ndarray, x: Tensor, a_exe: Tensor) -> None:
        for env in np.flatnonzero(episodes >= 0):
            self._steps.setdefault(int(episodes[env]), []).append((x[env].cpu(), a_exe[env].cpu()))

    def trajectories(self) -> list[Trajectory]:
        out = []
        for episode in sorted(self._steps):
            steps = self._steps[episode]
            out.append(Trajectory(torch.stack([s for s, _ in steps]), torch.stack([a for _, a in steps])))
        return out


@torch.no_grad()
def multistep_errors(dynamics: Any, trajectories: list[Trajectory], horizon: int) -> dict[str, np.ndarray]:
    """Per trajectory and horizon k = 1..`horizon`, the mean over start states of the squared prediction
    error (averaged over the encoded dims): `mse` and `relative_mse` (divided by the targets' variance
    pooled over all trajectories), each of shape (n_trajectories, horizon). Trajectories shorter than
    horizon + 1 steps are skipped; at least one must be long enough."""
    if horizon < 1:
        raise ValueError(f"horizon must be at least 1, got {horizon}")
    usable = [t for t in trajectories if t.states.shape[0] > horizon]
    if not usable:
        longest = max((t.states.shape[0] for t in trajectories), default=0)
        raise ValueError(f"no rollout has more than {horizon} steps (the longest has {longest})")
    # In float64: a free A with spectral radius ~16 multiplies the error by ~250 a step, which overflows
    # float32 before k = 20; the comparison should show how fast it grows, not `inf`.
    dynamics = copy.deepcopy(dynamics).double()
    usable = [Trajectory(t.states.double(), t.actions.double()) for t in usable]
    encoded = [dynamics.encode(t.states) for t in usable]
    pooled = torch.cat(encoded)
    variance = pooled.var(dim=0, unbiased=False).mean().clamp_min(1e-12)
    mse = np.zeros((len(usable), horizon))
    for i, (traj, targets) in enumerate(zip(usable, encoded, strict=True)):
        starts = traj.states.shape[0] - horizon  # every t with t + horizon inside the episode
        prediction = targets[:starts]
        for k in range(1, horizon + 1):
            prediction = dynamics.step_encoded(prediction, traj.actions[k - 1 : k - 1 + starts])
            error = (prediction - targets[k : k + starts]).pow(2).mean(dim=-1)
            mse[i, k - 1] = error.mean().item()
    return {"mse": mse, "relative_mse": mse / variance.item()}
