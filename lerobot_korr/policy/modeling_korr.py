"""`KORRPolicy`: Koopman-guided online residual refinement (KORR) of a frozen LeRobot chunking policy.

The base policy (any LeRobot diffusion checkpoint; ACT works too) predicts action chunks; a small Gaussian
residual MLP corrects every executed step. With `dynamics="koopman"` the residual conditions on the
imagined next latent z' = A g(x_t) + B a_base_t of a deep Koopman model; `"none"` is ResiP (the residual
sees [x_t, a_base_t]) and `"mlp"` is ResiP with a non-linear dynamics model (it sees f(x_t, a_base_t)).

`KORRPolicy` is the LeRobot-facing class. It composes the frozen base (`base.py`: finding, checking, loading
and stepping the base checkpoint), the residual (`residual.py`: actor, critic and dynamics, `koopman.py`)
and the Hub card (`card.py`).

API contract for the trainers (PPO and the off-policy TD3)
==========================================================
All tensors are batched over sub-envs (B). "Normalized" means the base policy's normalized spaces, as
produced by the base checkpoint's own saved pre-processor; the residual, critic and dynamics all live there.

State vector x: the normalized base inputs of type STATE and ENV, flattened and concatenated in
`policy.state_keys` order: `observation.state` first, then the other state-like keys in the base config's
order (for the furniture base: observation.state (16) then observation.environment_state (42), so
state_dim = 58). Images are never part of x.

    policy.reset(env_ids: Sequence[int] | None = None) -> None
        Clear the chunk queues (and observation history) of all sub-envs, or only of `env_ids`.
    policy.state_vector(observation: dict[str, Tensor]) -> Tensor (B, state_dim)
        Raw batched env observation (keys as LeRobot's `preprocess_observation` produces) -> normalized x.
    policy.base_action(observation: dict[str, Tensor]) -> Tensor (B, A)          [no grad]
        Raw observation -> normalized base action popped from per-env chunk queues. A sub-env whose queue
        is empty gets a fresh chunk; the base runs batched over those sub-envs only.
    policy.normalized_inputs(observation) -> (x, a_base)
        Both of the above with a single pass of the base pre-processor (cheaper in rollouts).
    policy.get_action_and_value(x, a_base, residual=None, deterministic=False, noise=None) -> KORRActionValue
        Fields: residual (B, A): the Gaussian sample (pre-scale, drawn with `noise` when given), its mean if
        deterministic, or the given one; log_prob (B,); entropy (B,); value (B,); mean (B, A).
    policy.exploration_noise(like) -> Tensor (B, A)
        The step's standard-normal noise for the residual's sample: fresh per step, or held per sub-env
        over its base chunk (`exploration_noise="chunk"`).
    policy.get_value(x, a_base=None) -> Tensor (B,)
        V(x), or V(x, a_base) with `critic_input="state_base_action"`.
    policy.executed_action(a_base, residual) -> Tensor (B, A)
        Normalized a_exe = a_base + config.action_scale * residual.
    policy.residual_mean(x, a_base) -> Tensor (B, A)
        The actor's mean residual; tanh(mu) with `residual_squash="tanh"` (the off-policy actor). Every
        acting path above starts from it, so a save acts alike whichever algorithm trained it.
    policy.fresh_inputs(observation) -> (x, a_base) / policy.fresh_chunk_actions(history) -> (B, A)
        The first action of a fresh base chunk at an observation (or a normalized observation history),
        the queues untouched: the off-policy learner's bootstrap at a truncation and its demo relabelling.
    policy.unnormalize_action(a_norm) -> Tensor (B, A)
        Normalized action -> raw env action with the base's own post-processor (returned on CPU, where
        LeRobot's post-processors put actions).
    policy.imagine(x, a) -> Tensor: the dynamics' prediction the actor conditions on (z' for koopman,
        x' for mlp, [x, a] for none).
    policy.dynamics_loss(x, a_exe, x_next, mask=None) -> Tensor (scalar)
        koopman: MSE between g(x_{t+1}) and A g(x_t) + B a_t; mlp: MSE between f(x_t, a_t) and x_{t+1};
        both averaged over feature dims and over the rows where mask == 1. none: a constant 0 (no grad).
    policy.actor_parameters() / policy.critic_parameters() / policy.dynamics_parameters()
        Disjoint iterables for separate optimizers (the paper steps the dynamics with the actor).

`config.detach_dynamics_from_rl=True` is the paper's "w/o bkp" ablation: the actor input is detached, so
only the dynamics loss trains g, A, B. The Koopman loss weight belongs to the trainer.

LeRobot behaviour
=================
`select_action` / `predict_action_chunk` take raw batched observations and return raw actions (the `korr`
pre/post-processors only rename, batch and move devices; normalization is the base's). `forward` trains the
dynamics offline on (x_t, a_t, x_{t+1}) demonstration transitions, so stock `lerobot-train` warm-starts it.
`save_pretrained` writes only the residual, critic and dynamics weights plus the config, which references
the base: a Hub base by repo id pinned to a commit, a local base by its path relative to the save folder
(so a save and its base move together); loading rebuilds the base from that reference (a relative one
resolved against the save folder, never the working directory; a Hub one from the cache under
`HF_HUB_OFFLINE=1`). With `embed_base=True` a copy of the base is saved under `base/` and used instead.
`push_to_hub(repo_id, card_kwargs={"env_type", "task", "success_rates", "n_episodes"})` uploads that plus a
model card (`make_model_card`) naming the base, the env and task and the success rates; an upload records
a local base by its absolute path, since nothing sits beside a Hub copy.
"""

from __future__ import annotations

import copy
import os
import shutil
from collections.abc import Iterable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch
from huggingface_hub import ModelCard, hf_hub_download, snapshot_download
from huggingface_hub.constants import SAFETENSORS_SINGLE_FILE
from lerobot.configs import PreTrainedConfig
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import Tensor, nn

from . import card
from .base import (
    EMBEDDED_BASE_DIR,
    BaseCheckpointError,
    BaseSource,
    FrozenBase,
    check_safetensors_file,
    embedded_base_dir,
    find_base,
    portable_reference,
)
from .configuration_korr import KORRConfig
from .processor_korr import make_korr_pre_post_processors
from .residual import KORRActionValue, KORRResidual

__all__ = ["BaseCheckpointError", "KORRActionValue", "KORRPolicy", "check_safetensors_file"]

_CONFIG_KWARGS = (
    "force_download",
    "resume_download",
    "proxies",
    "token",
    "cache_dir",
    "local_files_only",
    "revision",
)
_HUB_KWARGS = ("revision", "cache_dir", "force_download", "token", "local_files_only")
# `state_dict()` names a korr policy's tensors as a save does (and as the class did before it was split into
# parts): the base's under `base.`, the residual's under their own names (`actor_mean.0.weight`, ...).
_NESTED_TO_FLAT = (("frozen_base.policy.", "base."), ("residual.", ""))


def _flatten_state_names(module: nn.Module, state_dict: dict[str, Tensor], prefix: str, *_: Any) -> None:
    for key in list(state_dict):
        for nested, flat in _NESTED_TO_FLAT:
            if key.startswith(prefix + nested):
                state_dict[prefix + flat + key[len(prefix + nested) :]] = state_dict.pop(key)
                break


def _nest_state_names(module: nn.Module, state_dict: dict[str, Tensor], prefix: str, *_: Any) -> None:
    for key in [k for k in state_dict if k.startswith(prefix)]:
        name = key[len(prefix) :]
        nested = (
            f"frozen_base.policy.{name[len('base.') :]}" if name.startswith("base.") else f"residual.{name}"
        )
        state_dict[prefix + nested] = state_dict.pop(key)


class KORRPolicy(PreTrainedPolicy):
    """A Koopman-guided Gaussian residual on a frozen LeRobot chunking policy (see the module docstring).

    `frozen_base` runs the base (`base.FrozenBase`), `residual` holds the actor, critic and dynamics
    (`residual.KORRResidual`); `base` is the frozen LeRobot policy itself.
    """

    config_class = KORRConfig
    name = "korr"

    def __init__(
        self,
        config: KORRConfig,
        *,
        base_relative_to: str | Path | None = None,
        embedded_base: str | Path | None = None,
        **kwargs: Any,
    ) -> None:
        """`from_pretrained` passes `base_relative_to`, the save folder a relative base reference was read
        from, and `embedded_base`, the base copy of an `embed_base=True` save."""
        super().__init__(config)
        self.config: KORRConfig = config
        if not config.base_policy_path:
            raise ValueError(
                "KORRConfig.base_policy_path is required: a Hub repo id or local directory of a LeRobot "
                "diffusion-policy checkpoint "
                "(e.g. --policy.base_policy_path=outputs/train/dp/pretrained_model)"
            )
        source = find_base(
            str(config.base_policy_path),
            config.base_policy_revision,
            relative_to=base_relative_to,
            embedded=embedded_base,
        )
        # In memory a local base is its absolute path (a save writes it relative to itself) and a Hub base is
        # pinned to the commit it was loaded at.
        config.base_policy_path = source.reference
        config.base_policy_revision = source.revision
        self.base_source: BaseSource = source
        self.frozen_base = FrozenBase(
            source.directory,
            str(config.device),
            config.base_num_inference_steps,
            noise_scheduler=config.base_noise_scheduler,
            initial_noise=config.base_initial_noise,
            noise_seed=config.base_noise_seed,
            runtime=config.base_runtime,
        )
        self.frozen_base.check_features(config.input_features, config.output_features)
        # A korr policy's features are its base's (see KORRConfig._save_pretrained).
        config.input_features, config.output_features = self.frozen_base.features()

        self.state_keys: list[str] = self.frozen_base.state_keys
        self.state_dim: int = self.frozen_base.state_dim
        self.action_dim: int = self.frozen_base.action_dim
        self.n_action_steps: int = self.frozen_base.n_action_steps
        self.n_obs_steps: int = self.frozen_base.n_obs_steps
        self.residual = KORRResidual(config, self.state_dim, self.action_dim)
        self.register_state_dict_post_hook(_flatten_state_names)
        self.register_load_state_dict_pre_hook(_nest_state_names)
        self._upload = False
        self.reset()

    # ------------------------------------------------------------------ the parts

    @property
    def base(self) -> PreTrainedPolicy:
        """The frozen LeRobot base policy."""
        return self.frozen_base.policy

    @property
    def base_config(self) -> PreTrainedConfig:
        return self.frozen_base.config

    @property
    def base_dir(self) -> Path:
        """The local checkpoint folder the base was loaded from."""
        return self.frozen_base.directory

    @property
    def base_preprocessor(self) -> Any:
        return self.frozen_base.preprocessor

    @property
    def base_postprocessor(self) -> Any:
        return self.frozen_base.postprocessor

    @property
    def dynamics(self) -> nn.Module:
        return self.residual.dynamics

    @property
    def actor_mean(self) -> nn.Sequential:
        return self.residual.actor_mean

    @property
    def actor_log_std(self) -> Tensor:
        return self.residual.actor_log_std

    @property
    def critic(self) -> nn.Sequential:
        return self.residual.critic

    # ------------------------------------------------------------------ parameter groups

    def actor_parameters(self) -> Iterator[nn.Parameter]:
        return self.residual.actor_parameters()

    def critic_parameters(self) -> Iterator[nn.Parameter]:
        return self.residual.critic_parameters()

    def dynamics_parameters(self) -> Iterator[nn.Parameter]:
        return self.residual.dynamics_parameters()

    def get_optim_params(self) -> Iterable[nn.Parameter]:
        # Offline (`lerobot-train`) training warm-starts the dynamics only; the residual needs online RL.
        if self.config.dynamics == "none":
            raise ValueError(
                "dynamics='none' (ResiP) has no dynamics model to train offline; lerobot-train with "
                "--policy.type=korr needs --policy.dynamics=koopman or mlp"
            )
        return list(self.dynamics_parameters())

    # ------------------------------------------------------------------ observations and the base

    def _state(self, normalized: dict[str, Tensor], frame: int | None = None) -> Tensor:
        x = self.frozen_base.state(normalized, frame)
        return x.clamp(-self.config.state_clip, self.config.state_clip)

    def state_vector(self, observation: dict[str, Tensor]) -> Tensor:
        """Raw batched observation -> normalized flat state x (B, state_dim) in `state_keys` order."""
        return self._state(self.frozen_base.normalize(observation))

    @torch.no_grad()
    def base_action(self, observation: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """Raw batched observation -> normalized base action (B, A) from per-env chunk queues."""
        return self.frozen_base.actions(self.frozen_base.normalize(observation), noise)

    @torch.no_grad()
    def normalized_inputs(self, observation: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """(state_vector, base_action) of a raw observation with one pass of the base pre-processor."""
        normalized = self.frozen_base.normalize(observation)
        return self._state(normalized), self.frozen_base.actions(normalized)

    def normalized_state(self, normalized: dict[str, Tensor], frame: int | None = None) -> Tensor:
        """x (B, state_dim) of inputs the base's pre-processor already normalized (`frame` picks one step
        of (B, T, D) inputs), clipped as `state_vector` clips."""
        return self._state(normalized, frame)

    @torch.no_grad()
    def fresh_inputs(self, observation: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """(x, a_base) of a raw observation with a_base the first action of a fresh base chunk there (a
        history base sees the observation repeated); the queues are untouched. The off-policy learner
        bootstraps a truncated episode from its last observation, where the rollout never asks the base."""
        normalized = self.frozen_base.normalize(observation)
        return self._state(normalized), self.frozen_base.chunk(normalized)[:, 0]

    @torch.no_grad()
    def fresh_chunk_actions(self, history: dict[str, Tensor]) -> Tensor:
        """The first action (B, A) of a fresh base chunk for each row of normalized base inputs: (B,
        n_obs_steps, ...) per input key for a base that takes an observation history, (B, ...) otherwise.
        That is what the base executes at the first step of a chunk it starts there, with its configured
        sampler and starting noise; the queues are untouched. Used to relabel demonstrations with the
        base's own action."""
        # FrozenBase's chunk prediction for explicit histories: `chunk` would repeat the current frame.
        return self.frozen_base._predict_chunk(dict(history), None)[:, 0]

    def residual_mean(self, x: Tensor, a_base: Tensor) -> Tensor:
        """The actor's mean residual (B, A), before `action_scale` (tanh-squashed under
        `residual_squash="tanh"`); `executed_action(a_base, residual_mean(x, a_base))` is the deterministic
        refined action."""
        return self.residual.residual_mean(x, a_base)

    def unnormalize_action(self, a_norm: Tensor) -> Tensor:
        """Normalized action (B, A) -> raw env action with the base's own post-processor."""
        return self.frozen_base.unnormalize(a_norm)

    def normalize_action(self, a_raw: Tensor) -> Tensor:
        """Raw action (..., A) -> the base's normalized action space (the inverse of `unnormalize_action`)."""
        return self.frozen_base.normalize_action(a_raw)

    def reset(self, env_ids: Sequence[int] | Tensor | None = None) -> None:
        """Clear the chunk queues and observation histories of all sub-envs, or of `env_ids` only."""
        self.frozen_base.reset(env_ids)
        if env_ids is None:
            # A reset sub-env starts a new chunk, which redraws its held noise; all of them: none is held.
            self._held_noise: Tensor | None = None

    # ------------------------------------------------------------------ residual actor, critic, dynamics

    def set_goal(self, observation: dict[str, Tensor] | Tensor) -> None:
        """Set the goal for a goal-conditioned residual: a raw observation (batch of 1) or a normalized x."""
        self.residual.set_goal(
            observation if isinstance(observation, Tensor) else self.state_vector(observation)
        )

    def imagine(self, x: Tensor, a: Tensor) -> Tensor:
        """What the actor conditions on: z' (koopman), x' (mlp) or [x, a] (none)."""
        return self.residual.imagine(x, a)

    def actor_input(self, x: Tensor, a_base: Tensor) -> Tensor:
        return self.residual.actor_input(x, a_base)

    def get_action_and_value(
        self,
        x: Tensor,
        a_base: Tensor,
        residual: Tensor | None = None,
        deterministic: bool = False,
        noise: Tensor | None = None,
    ) -> KORRActionValue:
        return self.residual.get_action_and_value(x, a_base, residual, deterministic, noise)

    def get_value(self, x: Tensor, a_base: Tensor | None = None) -> Tensor:
        return self.residual.get_value(x, a_base)

    def exploration_noise(self, like: Tensor) -> Tensor:
        """Standard-normal noise (B, A) for the residual's sample at this step: a fresh draw per step
        (`exploration_noise="step"`), or per sub-env one draw held until its base starts a new chunk
        ("chunk"). Call it after the step's base action, which says where a chunk started."""
        if self.config.exploration_noise == "step":
            return torch.randn_like(like)
        started = self.frozen_base.chunk_started
        held = self._held_noise
        if held is None or held.shape != like.shape or held.device != like.device or started is None:
            held = torch.randn_like(like)
        elif bool(started.any()):
            held = held.clone()
            held[started] = torch.randn_like(held[started])
        self._held_noise = held
        return held

    def executed_action(self, a_base: Tensor, residual: Tensor) -> Tensor:
        return self.residual.executed_action(a_base, residual)

    def dynamics_loss(self, x: Tensor, a_exe: Tensor, x_next: Tensor, mask: Tensor | None = None) -> Tensor:
        return self.residual.dynamics_loss(x, a_exe, x_next, mask)

    # ------------------------------------------------------------------ LeRobot policy interface

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """Raw batched observation -> raw action (B, A): base step + residual, unnormalized by the base."""
        normalized = self.frozen_base.normalize(batch)
        x = self._state(normalized)
        a_base = self.frozen_base.actions(normalized, noise)
        held = None if self.config.deterministic_eval else self.exploration_noise(a_base)
        residual = self.residual.execution_residual(x, a_base, held)
        return self.frozen_base.unnormalize(self.residual.executed_action(a_base, residual))

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """Raw observation -> raw action chunk (B, n_action_steps, A), without touching the queues.

        Every step of the base chunk gets the residual computed at the current state (the future states
        are unknown); `select_action` recomputes it at each executed step instead.
        """
        normalized = self.frozen_base.normalize(batch)
        x = self._state(normalized)
        chunk = self.frozen_base.chunk(normalized, noise)
        batch_size, steps, _ = chunk.shape
        flat_base = chunk.reshape(batch_size * steps, -1)
        flat_x = x.repeat_interleave(steps, dim=0)
        executed = self.residual.executed_action(
            flat_base, self.residual.execution_residual(flat_x, flat_base)
        )
        return self.frozen_base.unnormalize(executed).reshape(batch_size, steps, -1)

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """Offline dynamics loss on dataset transitions (x_t, a_t, x_{t+1}) for `lerobot-train`.

        Expects the frames `observation_delta_indices=[0, 1]` and `action_delta_indices=[0]` select:
        state-like keys of shape (B, 2, D), `action` (B, 1, A) or (B, A), and `*_is_pad` masks.
        """
        if self.config.dynamics == "none":
            raise ValueError("dynamics='none' has no dynamics model to train offline")
        raw: dict[str, Tensor] = {}
        for key in self.state_keys:
            if key not in batch:
                raise KeyError(f"training batch lacks {key!r}; got {sorted(batch)}")
            value = batch[key]
            if value.ndim < 3 or value.shape[1] < 2:
                raise ValueError(
                    f"{key} must hold (x_t, x_t+1) frames of shape (B, 2, D), got {tuple(value.shape)}"
                )
            raw[key] = value
        action = batch[ACTION]
        if action.ndim == 3:
            action = action[:, 0]
        normalized = self.frozen_base.preprocess({**raw, ACTION: action})
        device = normalized[ACTION].device
        x = self._state(normalized, frame=0)
        x_next = self._state(normalized, frame=1)
        for name, tensor in (("state", x), ("next state", x_next), ("action", normalized[ACTION])):
            if not bool(torch.isfinite(tensor).all()):
                raise ValueError(f"the training batch's {name} contains NaN or infinite values")
        mask = torch.ones(x.shape[0], dtype=torch.bool, device=device)
        for key in self.state_keys:
            pad = batch.get(f"{key}_is_pad")
            if pad is not None:
                mask &= ~pad[:, 1].to(device)
        pad = batch.get(f"{ACTION}_is_pad")
        if pad is not None:
            mask &= ~pad.reshape(pad.shape[0], -1)[:, 0].to(device)
        loss = self.dynamics_loss(x, normalized[ACTION].float(), x_next, mask)
        info = {"dynamics_loss": loss.item(), "valid_transitions": int(mask.sum().item())}
        if self.config.dynamics == "koopman":
            with torch.no_grad():
                info["lift_rms"] = self.dynamics.lift(x).pow(2).mean().sqrt().item()
        if reduction == "none":
            return loss.expand(x.shape[0]), info
        return loss, info

    # ------------------------------------------------------------------ saving and loading

    def _own_state_dict(self, state_dict: dict[str, Tensor] | None = None) -> dict[str, Tensor]:
        """What a save stores: the residual's tensors (a full `state_dict()` without the base's)."""
        source = self.residual.state_dict() if state_dict is None else state_dict
        return {k: v.detach().contiguous().cpu() for k, v in source.items() if not k.startswith("base.")}

    def _saved_base_reference(self, save_directory: Path) -> str:
        if self._upload:
            # A Hub copy has nothing beside it: a local base keeps its absolute path.
            return str(self.config.base_policy_path)
        return portable_reference(str(self.config.base_policy_path), save_directory)

    @contextmanager
    def recording_base_for_upload(self) -> Iterator[None]:
        """Saves inside this context are for a Hub upload (see `_saved_base_reference`)."""
        self._upload = True
        try:
            yield
        finally:
            self._upload = False

    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        """Write the config (with the portable base reference), the korr weights (no base) and processors."""
        save_directory = Path(save_directory)
        reference = self._saved_base_reference(save_directory)
        saved_config = copy.copy(self.config)
        saved_config.base_policy_path = reference
        saved_config._save_pretrained(save_directory)
        revision = self.config.base_policy_revision
        save_file(
            self._own_state_dict(state_dict),
            str(save_directory / SAFETENSORS_SINGLE_FILE),
            metadata={"format": "pt", "korr_base": f"{reference}@{revision}" if revision else reference},
        )
        # The korr processors hold no statistics; writing them makes every save directory a complete
        # LeRobot checkpoint that `lerobot-eval --policy.path=...` can run.
        preprocessor, postprocessor = make_korr_pre_post_processors(self.config)
        preprocessor.save_pretrained(save_directory)
        postprocessor.save_pretrained(save_directory)
        if self.config.embed_base:
            target = save_directory / EMBEDDED_BASE_DIR
            target.mkdir(exist_ok=True)
            for item in self.base_dir.iterdir():
                if item.is_file() and item.suffix in (".json", ".safetensors"):
                    shutil.copy2(item, target / item.name)

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path: str | Path, **kwargs: Any) -> KORRPolicy:
        """Load a korr policy; its base is rebuilt from the reference in its config.

        A relative base reference is resolved against the save's folder when the config is the save's own
        (read here, or by LeRobot's CLIs, which set `config.pretrained_path`); a config passed without a
        `pretrained_path` (a training run's) keeps its references relative to the working directory.
        """
        model_id = str(pretrained_name_or_path)
        hub_kwargs = {k: kwargs[k] for k in _HUB_KWARGS if kwargs.get(k) is not None}
        if os.path.isdir(model_id):
            weights = Path(model_id) / SAFETENSORS_SINGLE_FILE
            if not weights.is_file():
                raise FileNotFoundError(
                    f"{model_id} has no {SAFETENSORS_SINGLE_FILE}; is it a korr checkpoint?"
                )
        else:
            weights = Path(hf_hub_download(repo_id=model_id, filename=SAFETENSORS_SINGLE_FILE, **hub_kwargs))
        # Fail on a corrupt file before the (possibly expensive) base policy is built.
        check_safetensors_file(weights, "korr policy weights")
        save_dir = weights.parent  # the local folder, or the Hub snapshot the files came from
        config = kwargs.pop("config", None)
        own_config = config is None or config.pretrained_path is not None
        if config is None:
            config_kwargs = {k: v for k, v in kwargs.items() if k in _CONFIG_KWARGS}
            config = PreTrainedConfig.from_pretrained(pretrained_name_or_path, **config_kwargs)
        if own_config:
            kwargs["base_relative_to"] = save_dir
        if getattr(config, "embed_base", False):
            if not os.path.isdir(model_id):
                save_dir = Path(
                    snapshot_download(
                        repo_id=model_id, allow_patterns=[f"{EMBEDDED_BASE_DIR}/*"], **hub_kwargs
                    )
                )
            kwargs["embedded_base"] = embedded_base_dir(save_dir, model_id)
        return super().from_pretrained(pretrained_name_or_path, config=config, **kwargs)

    @classmethod
    def _load_as_safetensor(
        cls, model: KORRPolicy, model_file: str, map_location: str, strict: bool
    ) -> KORRPolicy:
        check_safetensors_file(model_file, "korr policy weights")
        try:
            state = load_file(model_file, device="cpu")
        except (SafetensorError, OSError) as e:
            raise ValueError(f"korr policy weights {model_file} are corrupt: {e}") from e
        expected = model._own_state_dict()
        missing = sorted(set(expected) - set(state))
        unexpected = sorted(set(state) - set(expected))
        if missing or unexpected:
            raise ValueError(
                f"korr policy weights {model_file} do not match its config "
                f"(dynamics={model.config.dynamics}, "
                f"goal_conditioned={model.config.goal_conditioned}): missing {missing[:5]}, "
                f"unexpected {unexpected[:5]}"
            )
        for key, value in state.items():
            if tuple(value.shape) != tuple(expected[key].shape):
                raise ValueError(
                    f"korr policy weights {model_file}: {key} has shape {tuple(value.shape)}, "
                    f"the config builds {tuple(expected[key].shape)}"
                )
        model.residual.load_state_dict(state)
        return model

    # ------------------------------------------------------------------ the Hub

    def make_model_card(self, *args: Any, **kwargs: Any) -> ModelCard:
        """A model card naming the base (pinned), the env and task, and the measured success rates.

        Arguments are `card.make_model_card`'s: env_type, task, success_rates, n_episodes, dataset_repo_id,
        notes.
        """
        return card.make_model_card(self, *args, **kwargs)

    def generate_model_card(
        self,
        dataset_repo_id: str,
        model_type: str,
        license: str | None,
        tags: list[str] | None,
        cfg: Any = None,
        dataset_meta: Any = None,
    ) -> ModelCard:
        """The card `lerobot-train`'s `push_model_to_hub` writes: the korr card with the env from `cfg`."""
        env = getattr(cfg, "env", None) if cfg is not None else None
        return self.make_model_card(
            env_type=getattr(env, "type", None),
            task=getattr(env, "task", None),
            dataset_repo_id=dataset_repo_id,
        )

    def push_model_to_hub(self, cfg: Any, *args: Any, **kwargs: Any) -> None:
        """`lerobot-train`'s push (`--policy.push_to_hub=true`), saving as for any upload."""
        with self.recording_base_for_upload():
            super().push_model_to_hub(cfg, *args, **kwargs)

    def push_to_hub(self, repo_id: str, **kwargs: Any) -> str:
        """Upload the korr checkpoint (config, weights, processors) and a model card in one commit.

        Keywords are `card.push_to_hub`'s (`commit_message`, `private`, `token`, `branch`, `create_pr`,
        `allow_patterns`, `ignore_patterns`, `delete_patterns`, `card_kwargs`); `card_kwargs` are
        `make_model_card`'s: env_type, task, success_rates, n_episodes, dataset_repo_id, notes.
        """
        return card.push_to_hub(self, repo_id, **kwargs)
