"""Dynamics models the residual conditions on: deep Koopman (KORR), a non-linear MLP, and none (ResiP).

All of them work in the base policy's normalized state/action spaces and share one interface:

    imagine(x, a) -> (B, output_dim)    what the residual actor conditions on
    loss(x, a, x_next, mask) -> scalar  the model's prediction loss on transitions
    encode(x) -> (B, encoded_dim)       the space a goal state is compared in (g(x) for Koopman, else x)
    step_encoded(e, a) -> (B, encoded_dim)  one predicted step inside that space, so predictions can be
                                        chained over many steps (Koopman: A z + B a; MLP: f(x, a))
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn


def make_activation(name: str) -> nn.Module:
    activations = {"relu": nn.ReLU, "tanh": nn.Tanh, "gelu": nn.GELU, "elu": nn.ELU}
    if name not in activations:
        raise ValueError(f"Unknown activation {name!r}; choose one of {sorted(activations)}")
    return activations[name]()


def masked_mse(prediction: Tensor, target: Tensor, mask: Tensor | None) -> Tensor:
    """Mean squared error over feature dims and over the rows where `mask` is 1 (all rows if None)."""
    if mask is None:
        return F.mse_loss(prediction, target)
    per_row = (prediction - target).pow(2).mean(dim=-1)
    weights = mask.to(per_row.dtype).reshape(per_row.shape)
    return (per_row * weights).sum() / weights.sum().clamp_min(1.0)


class KoopmanOperator(nn.Module):
    """The linear latent transition A (lift x lift) and control matrix B (lift x action).

    `parameterization="free"` uses A as is (the official code: N(0, 1) entries, no constraint).
    `parameterization="stable"` stores an unconstrained W and uses A = W * min(1, rho / sigma_max(W)), so
    that ||A||_2 <= rho and therefore the spectral radius of A is at most rho (the latent rollout under zero
    control cannot blow up). sigma_max is computed exactly (it is differentiable almost everywhere) and
    cached while gradients are off, so per-step inference does not pay for an SVD.
    """

    def __init__(
        self,
        lift_dim: int,
        action_dim: int,
        parameterization: str = "stable",
        init_std: float = 1.0,
        max_spectral_norm: float = 1.0,
    ) -> None:
        super().__init__()
        if parameterization not in ("free", "stable"):
            raise ValueError(f"Unknown Koopman parameterization {parameterization!r}")
        self.parameterization = parameterization
        self.max_spectral_norm = float(max_spectral_norm)
        self.weight_a = nn.Parameter(torch.randn(lift_dim, lift_dim) * init_std)
        self.weight_b = nn.Parameter(torch.randn(lift_dim, action_dim) * init_std)
        self._cached_a: Tensor | None = None
        self._cache_key: tuple | None = None

    def matrix_a(self) -> Tensor:
        if self.parameterization == "free":
            return self.weight_a
        if torch.is_grad_enabled() and self.weight_a.requires_grad:
            return self._contract(self.weight_a)
        key = (self.weight_a.data_ptr(), self.weight_a._version, self.weight_a.device, self.weight_a.dtype)
        if self._cache_key != key or self._cached_a is None:
            with torch.no_grad():
                self._cached_a = self._contract(self.weight_a)
            self._cache_key = key
        return self._cached_a

    def _contract(self, weight: Tensor) -> Tensor:
        sigma = torch.linalg.matrix_norm(weight, ord=2)
        return weight * torch.clamp(self.max_spectral_norm / sigma, max=1.0)

    @property
    def matrix_b(self) -> Tensor:
        return self.weight_b

    def forward(self, z: Tensor, action: Tensor) -> Tensor:
        return z @ self.matrix_a().T + action @ self.weight_b.T

    @torch.no_grad()
    def spectral_radius(self) -> float:
        return torch.linalg.eigvals(self.matrix_a().double()).abs().max().item()


class KoopmanDynamics(nn.Module):
    """Deep Koopman model: lift g_theta(x) (an MLP), then z_{t+1} = A g(x_t) + B a_t."""

    def __init__(
        self,
        state_dim: int,
        action_dim: int,
        lift_dim: int,
        hidden_dims: tuple[int, ...] = (256,),
        parameterization: str = "stable",
        init_std: float = 1.0,
        max_spectral_norm: float = 1.0,
    ) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = state_dim
        for hidden in hidden_dims:
            layers += [nn.Linear(width, hidden), nn.ReLU()]
            width = hidden
        layers.append(nn.Linear(width, lift_dim))
        self.lift = nn.Sequential(*layers)
        self.operator = KoopmanOperator(lift_dim, action_dim, parameterization, init_std, max_spectral_norm)
        self.output_dim = lift_dim
        self.encoded_dim = lift_dim

    def imagine(self, x: Tensor, action: Tensor) -> Tensor:
        """The imagined next latent z' = A g(x) + B a."""
        return self.operator(self.lift(x), action)

    def loss(self, x: Tensor, action: Tensor, x_next: Tensor, mask: Tensor | None = None) -> Tensor:
        """Koopman prediction loss ||g(x_{t+1}) - (A g(x_t) + B a_t)||^2 (MSE, as in the paper)."""
        return masked_mse(self.imagine(x, action), self.lift(x_next), mask)

    def encode(self, x: Tensor) -> Tensor:
        """The imagined latent lives in the lifted space, so a goal is compared there too."""
        return self.lift(x)

    def step_encoded(self, z: Tensor, action: Tensor) -> Tensor:
        return self.operator(z, action)


class MLPDynamics(nn.Module):
    """Non-linear baseline (the paper's appendix E): a 2-layer MLP predicts the next state.

    It predicts the change of state and adds it to x: the same function class as predicting x' directly,
    but the identity is free, which makes the 10 Hz transitions (x' close to x) easy to fit.
    """

    def __init__(self, state_dim: int, action_dim: int, hidden_dim: int = 256) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(state_dim + action_dim, hidden_dim),
            nn.ReLU(),
            nn.Linear(hidden_dim, hidden_dim),
            nn.ReLU(),
            nn.Linear(hidden_dim, state_dim),
        )
        self.output_dim = state_dim
        self.encoded_dim = state_dim

    def imagine(self, x: Tensor, action: Tensor) -> Tensor:
        return x + self.net(torch.cat([x, action], dim=-1))

    def loss(self, x: Tensor, action: Tensor, x_next: Tensor, mask: Tensor | None = None) -> Tensor:
        return masked_mse(self.imagine(x, action), x_next, mask)

    def encode(self, x: Tensor) -> Tensor:
        return x

    def step_encoded(self, x: Tensor, action: Tensor) -> Tensor:
        return self.imagine(x, action)


class NoDynamics(nn.Module):
    """ResiP: no dynamics model; the actor sees the state and the base action, [x, a]."""

    def __init__(self, state_dim: int, action_dim: int) -> None:
        super().__init__()
        self.output_dim = state_dim + action_dim
        self.encoded_dim = state_dim

    def imagine(self, x: Tensor, action: Tensor) -> Tensor:
        return torch.cat([x, action], dim=-1)

    def loss(self, x: Tensor, action: Tensor, x_next: Tensor, mask: Tensor | None = None) -> Tensor:
        """A constant 0 without gradient: there is nothing to train."""
        return torch.zeros((), device=x.device)

    def encode(self, x: Tensor) -> Tensor:
        return x

    def step_encoded(self, x: Tensor, action: Tensor) -> Tensor:
        raise TypeError("ResiP (dynamics=none) has no dynamics model to predict with")
