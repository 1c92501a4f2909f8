"""How the frozen base's denoiser runs: eager PyTorch, or a TorchScript graph of the same weights.

A diffusion base spends its inference in the U-Net, called `num_inference_steps` times per chunk. A graph
traced once, frozen (weights folded in) and optimized for inference runs one pass of the committed base
1.18-1.23x faster than eager at batch 16 and 8, outputs within 3e-6 of eager
(`results/bench_base_runtime_2core_quiet.txt`, `_quiet_onnx.txt`); `torch.compile` (inductor) gave
1.03-1.08x after minutes of compiling, ONNX Runtime 1.32 (CPU) 0.85x and 1.12x. In the whole rollout loop
the graph gained nothing measurable (`results/bench_train_overlap_2core_torchscript.txt`, docs/speed.md).

TorchScript is in maintenance in PyTorch 2.x (tracing warns that it is deprecated); eager stays the
default and the graph is a speed option whose outputs `tests/test_base_runtime.py` checks against eager.
"""

from __future__ import annotations

import threading
import warnings
from typing import Any

import torch
from torch import Tensor, nn

from lerobot_korr.policy.configuration_korr import BASE_RUNTIME_CHOICES

# The largest difference between a graph's output and eager's that the tests accept, in the U-Net's
# (normalized action) units: float32 rounding of reordered kernels, about 1e-6 measured.
GRAPH_TOLERANCE = 1e-4


class _ClassForward(nn.Module):
    """`module`'s own class `forward`, for tracing: the module's `forward` attribute is the graph runner."""

    def __init__(self, module: nn.Module) -> None:
        super().__init__()
        self.module = module

    def forward(self, *args: Tensor) -> Tensor:
        return type(self.module).forward(self.module, *args)


class GraphForward:
    """Stands in for a module's `forward`: runs a TorchScript graph of it, traced at the first call (the
    input shapes are known only then) and again for each new device. The batch dimension stays free in
    the trace, so one graph serves every batch size. Thread-safe: rollout threads share the base."""

    def __init__(self, module: nn.Module, argument_names: tuple[str, ...]) -> None:
        self.module = module
        self.argument_names = argument_names
        self._graphs: dict[torch.device, torch.jit.ScriptModule] = {}
        self._lock = threading.Lock()

    def _positional(self, args: tuple[Any, ...], kwargs: dict[str, Any]) -> tuple[Tensor, ...]:
        named = dict(zip(self.argument_names, args, strict=False))
        named.update(kwargs)
        values = tuple(named.get(name) for name in self.argument_names)
        if any(not isinstance(v, Tensor) for v in values):
            kinds = {name: type(v).__name__ for name, v in zip(self.argument_names, values, strict=True)}
            raise TypeError(
                f"base_runtime='torchscript' runs {type(self.module).__name__} on tensors only, got {kinds}; "
                "use base_runtime='eager' for this base"
            )
        return values

    def _graph(self, inputs: tuple[Tensor, ...]) -> torch.jit.ScriptModule:
        device = inputs[0].device
        graph = self._graphs.get(device)
        if graph is None:
            with self._lock:
                graph = self._graphs.get(device)
                if graph is None:
                    graph = trace_frozen(self.module, inputs)
                    self._graphs[device] = graph
        return graph

    def __call__(self, *args: Any, **kwargs: Any) -> Tensor:
        inputs = self._positional(args, kwargs)
        with torch.no_grad():
            return self._graph(inputs)(*inputs)


def trace_frozen(module: nn.Module, inputs: tuple[Tensor, ...]) -> torch.jit.ScriptModule:
    """A frozen, inference-optimized TorchScript graph of `module` (in eval mode) on example `inputs`."""
    plain = _ClassForward(module).eval()
    with torch.no_grad(), warnings.catch_warnings():
        # The deprecation notice is PyTorch's, about TorchScript as a whole (see the module docstring).
        warnings.filterwarnings("ignore", category=DeprecationWarning, module=r"torch\.jit")
        # GroupNorm's check that a group holds more than one value reads the sizes as a Python bool, which
        # the trace keeps as a constant; it only ever raises, so the graph holds for every batch size
        # (tests/test_base_runtime.py checks 1, 4 and 7 against eager).
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        traced = torch.jit.trace(plain, inputs, check_trace=False)
        return torch.jit.optimize_for_inference(torch.jit.freeze(traced))


def use_runtime(policy: nn.Module, runtime: str) -> None:
    """Run `policy`'s denoiser (a LeRobot diffusion policy's `diffusion.unet`) with `runtime`.

    "eager" restores the module's own forward. The weights are untouched: the save, the state dict and the
    gradients (there are none, the base is frozen) are the same under both.
    """
    if runtime not in BASE_RUNTIME_CHOICES:
        raise ValueError(f"base_runtime must be one of {BASE_RUNTIME_CHOICES}, got {runtime!r}")
    unet = getattr(getattr(policy, "diffusion", None), "unet", None)
    if unet is None:
        if runtime == "eager":
            return
        raise ValueError(
            f"base_runtime={runtime!r} needs a diffusion base (a policy with diffusion.unet), "
            f"got {type(policy).__name__}; use base_runtime='eager'"
        )
    if runtime == "eager":
        unet.__dict__.pop("forward", None)
        return
    # LeRobot's DiffusionConditionalUnet1d.forward(x, timestep, global_cond=None); the denoising loop
    # passes global_cond by name.
    unet.forward = GraphForward(unet, ("x", "timestep", "global_cond"))
