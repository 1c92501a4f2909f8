"""The `korr` policy: a Koopman-guided residual around a frozen LeRobot diffusion policy.

Importing this package registers the `korr` type with LeRobot's `PreTrainedConfig` registry. The modeling
and processor modules are imported lazily by LeRobot's factory (`modeling_korr.KORRPolicy`,
`processor_korr.make_korr_pre_post_processors`) and by the names below on first access.
"""

from typing import Any

from .configuration_korr import KORRConfig

__all__ = ["KORRConfig", "KORRPolicy", "KORRActionValue", "make_korr_pre_post_processors"]


def __getattr__(name: str) -> Any:
    # Lazy so that registering the policy type does not import torch-heavy modeling code.
    if name in ("KORRPolicy", "KORRActionValue"):
        from . import modeling_korr

        return getattr(modeling_korr, name)
    if name == "make_korr_pre_post_processors":
        from .processor_korr import make_korr_pre_post_processors

        return make_korr_pre_post_processors
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
