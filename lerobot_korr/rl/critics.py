"""The off-policy learner's Q ensemble: independent LayerNorm MLP heads on [x, a_base, a_exe], evaluated
together (RLPD / ResFiT critics: LayerNorm keeps the values of actions the data never took bounded)."""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn
from torch.nn import functional as F  # noqa: N812


class QEnsemble(nn.Module):
    """`num_heads` MLPs of `num_layers` hidden layers of width `hidden` (Linear -> LayerNorm -> ReLU), one
    scalar out each. `forward(inputs (B, D)) -> (num_heads, B)`.

    The heads' weights are stacked into (heads, in, out) tensors, so each layer of every head is one
    batched matmul: on a CPU that costs a fraction of ten small matmuls with their own dispatch, and the
    optimizer steps a handful of tensors instead of ten heads' worth.
    """

    def __init__(self, in_dim: int, hidden: int, num_layers: int, num_heads: int, layer_norm: bool = True):
        super().__init__()
        self.in_dim, self.hidden, self.num_heads, self.layer_norm = in_dim, hidden, num_heads, layer_norm
        dims = [in_dim] + [hidden] * num_layers + [1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for i, (fan_in, fan_out) in enumerate(zip(dims[:-1], dims[1:], strict=True)):
            weight = torch.empty(num_heads, fan_in, fan_out)
            last = i == len(dims) - 2
            for head in range(num_heads):
                # Orthogonal, as ResFiT's critics (`orth=1`); ReLU layers with gain sqrt(2).
                nn.init.orthogonal_(weight[head], gain=1.0 if last else math.sqrt(2))
            self.weights.append(nn.Parameter(weight))
            self.biases.append(nn.Parameter(torch.zeros(num_heads, 1, fan_out)))
        self.norm_weights = nn.ParameterList()
        self.norm_biases = nn.ParameterList()
        if layer_norm:
            for _ in range(num_layers):
                self.norm_weights.append(nn.Parameter(torch.ones(num_heads, 1, hidden)))
                self.norm_biases.append(nn.Parameter(torch.zeros(num_heads, 1, hidden)))

    def forward(self, inputs: Tensor) -> Tensor:
        h = inputs.unsqueeze(0).expand(self.num_heads, *inputs.shape)
        last = len(self.weights) - 1
        for i, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = torch.baddbmm(bias, h, weight)
            if i == last:
                break
            if self.layer_norm:
                h = F.layer_norm(h, (self.hidden,)) * self.norm_weights[i] + self.norm_biases[i]
            h = F.relu(h)
        return h.squeeze(-1)


@torch.no_grad()
def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    """target <- (1 - tau) * target + tau * source, parameter by parameter; buffers are copied."""
    target_params = list(target.parameters())
    source_params = list(source.parameters())
    if len(target_params) != len(source_params):
        raise ValueError("the target and its source have different parameters")
    torch._foreach_lerp_(target_params, source_params, tau)
    for t, s in zip(target.buffers(), source.buffers(), strict=True):
        t.copy_(s)
