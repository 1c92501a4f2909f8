"""`KORRPolicy`: Koopman-guided online residual refinement (KORR) of a frozen LeRobot chunking policy.

The base policy (any LeRobot diffusion checkpoint; ACT works too) predicts action chunks; a small Gaussian
residual MLP corrects every executed step. With `dynamics="koopman"` the residual conditions on the
imagined next latent z' = A g(x_t) + B a_base_t of a deep Koopman model; `"none"` is ResiP (the residual
sees [x_t, a_base_t]) and `"mlp"` is ResiP with a non-linear dynamics model (it sees f(x_t, a_base_t)).

API contract for the PPO trainer
================================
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
    policy.get_action_and_value(x, a_base, residual=None, deterministic=False) -> KORRActionValue
        Fields: residual (B, A): the Gaussian sample (pre-scale), its mean if deterministic, or the given
        one; log_prob (B,); entropy (B,); value (B,); mean (B, A).
    policy.get_value(x) -> Tensor (B,)
    policy.executed_action(a_base, residual) -> Tensor (B, A)
        Normalized a_exe = a_base + config.action_scale * residual.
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
the base (a Hub base pinned to a commit); loading rebuilds the base from that reference (from the cache
under `HF_HUB_OFFLINE=1`). With `embed_base=True` a copy of the base is saved under `base/` and used
instead. `push_to_hub(repo_id, card_kwargs={"env_type", "task", "success_rates", "n_episodes"})` uploads
that plus a model card (`make_model_card`) naming the base, the env and task and the success rates.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import shutil
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import Any, NamedTuple

import torch
from huggingface_hub import HfApi, ModelCard, hf_hub_download, snapshot_download
from huggingface_hub.constants import CONFIG_NAME, SAFETENSORS_SINGLE_FILE
from huggingface_hub.errors import (
    EntryNotFoundError,
    HfHubHTTPError,
    HFValidationError,
    LocalEntryNotFoundError,
    RepositoryNotFoundError,
    RevisionNotFoundError,
)
from huggingface_hub.utils import validate_repo_id
from lerobot.configs import FeatureType, PolicyFeature, PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.processor import DeviceProcessorStep
from lerobot.utils.constants import (
    ACTION,
    OBS_STATE,
    POLICY_POSTPROCESSOR_DEFAULT_NAME,
    POLICY_PREPROCESSOR_DEFAULT_NAME,
)
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file
from torch import Tensor, nn
from torch.distributions import Normal

from .configuration_korr import KORRConfig
from .koopman import KoopmanDynamics, MLPDynamics, make_activation
from .processor_korr import make_korr_pre_post_processors

logger = logging.getLogger(__name__)

# Policy types whose `predict_action_chunk` we know how to feed from outside their own queues.
# Diffusion takes (B, n_obs_steps, ...) observation histories, the others a single (B, ...) observation.
SUPPORTED_BASE_TYPES = ("diffusion", "act")
_HISTORY_BASE_TYPES = ("diffusion",)
_STATE_LIKE = (FeatureType.STATE, FeatureType.ENV)
_REQUIRED_BASE_FILES = (
    CONFIG_NAME,
    SAFETENSORS_SINGLE_FILE,
    f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json",
    f"{POLICY_POSTPROCESSOR_DEFAULT_NAME}.json",
)
_COMMIT_RE = re.compile(r"^[0-9a-f]{40}$")
# Where a checkpoint saved with `embed_base=True` keeps its copy of the base checkpoint.
EMBEDDED_BASE_DIR = "base"
_CONFIG_KWARGS = (
    "force_download",
    "resume_download",
    "proxies",
    "token",
    "cache_dir",
    "local_files_only",
    "revision",
)


class KORRActionValue(NamedTuple):
    residual: Tensor
    log_prob: Tensor
    entropy: Tensor
    value: Tensor
    mean: Tensor


class BaseCheckpointError(ValueError):
    """The base policy reference does not resolve to a usable LeRobot chunking-policy checkpoint."""


def check_safetensors_file(path: str | Path, what: str) -> list[str]:
    """Open a safetensors file's header and return its tensor names; a clear error if it is corrupt."""
    try:
        with safe_open(str(path), framework="pt") as f:
            return list(f.keys())
    except (SafetensorError, OSError, ValueError) as e:
        raise ValueError(
            f"{what}: {path} is not a readable safetensors file (corrupt or truncated?): {e}"
        ) from e


def _looks_like_local_path(reference: str) -> bool:
    return (
        reference.startswith(("/", "./", "../", "~", "."))
        or reference.count("/") > 1
        or "\\" in reference
        or Path(reference).suffix in (".json", ".safetensors")
    )


def resolve_base_checkpoint(reference: str, revision: str | None) -> tuple[Path, str | None]:
    """Turn a base reference into a local checkpoint directory and, for a Hub repo, its commit hash.

    A Hub repo is fetched with `snapshot_download` (which honours `HF_HUB_OFFLINE=1` by serving the
    cache); the snapshot directory is named after the commit, which is what gets pinned.
    """
    local = Path(reference).expanduser()
    if local.is_dir():
        _check_checkpoint_dir(local, reference)
        return local.resolve(), None
    if local.exists():
        raise BaseCheckpointError(
            f"base_policy_path {reference!r} is a file, not a LeRobot checkpoint directory"
        )
    if _looks_like_local_path(reference):
        raise BaseCheckpointError(f"base_policy_path {reference!r} does not exist")
    try:
        validate_repo_id(reference)
    except HFValidationError as e:
        raise BaseCheckpointError(
            f"base_policy_path {reference!r} is neither an existing directory nor a valid Hub repo id"
        ) from e
    try:
        snapshot = Path(
            snapshot_download(
                repo_id=reference,
                revision=revision,
                allow_patterns=["*.json", "*.safetensors"],
            )
        )
    except (RepositoryNotFoundError, RevisionNotFoundError, EntryNotFoundError, LocalEntryNotFoundError) as e:
        where = f"{reference}@{revision}" if revision else reference
        raise BaseCheckpointError(
            f"base policy {where!r} is not a local directory and could not be fetched from the Hub "
            f"(offline={os.environ.get('HF_HUB_OFFLINE', '0')}): {e}"
        ) from e
    except HfHubHTTPError as e:
        raise BaseCheckpointError(f"fetching base policy {reference!r} from the Hub failed: {e}") from e
    _check_checkpoint_dir(snapshot, reference)
    commit = snapshot.name if _COMMIT_RE.match(snapshot.name) else revision
    return snapshot, commit


def _check_checkpoint_dir(directory: Path, reference: str) -> None:
    missing = [name for name in _REQUIRED_BASE_FILES if not (directory / name).is_file()]
    if missing:
        raise BaseCheckpointError(
            f"base_policy_path {reference!r} is not a LeRobot policy checkpoint: "
            f"missing {', '.join(missing)} "
            f"(expected a directory written by PreTrainedPolicy.save_pretrained plus its saved processors)"
        )
    try:
        policy_type = json.loads((directory / CONFIG_NAME).read_text()).get("type")
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise BaseCheckpointError(f"base policy {reference!r}: {CONFIG_NAME} is not valid JSON: {e}") from e
    if not policy_type:
        raise BaseCheckpointError(f"base policy {reference!r}: {CONFIG_NAME} has no 'type' field")
    if policy_type == "korr":
        raise BaseCheckpointError(f"base policy {reference!r} is itself a korr policy; use its base instead")
    if policy_type not in SUPPORTED_BASE_TYPES:
        raise BaseCheckpointError(
            f"base policy {reference!r} has type {policy_type!r}, which is not a supported chunking policy "
            f"(supported: {', '.join(SUPPORTED_BASE_TYPES)})"
        )
    check_safetensors_file(directory / SAFETENSORS_SINGLE_FILE, f"base policy {reference!r}")


def _device_override(directory: Path, device: str) -> dict[str, Any]:
    # A base trained on a GPU saved `device: cuda` in its pre-processor; run it where the korr policy runs.
    steps = json.loads((directory / f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json").read_text()).get("steps", [])
    if any(step.get("registry_name") == "device_processor" for step in steps):
        return {"device_processor": {"device": device}}
    return {}


def _layer(in_dim: int, out_dim: int, std: float, bias: bool = True, bias_const: float = 0.0) -> nn.Linear:
    layer = nn.Linear(in_dim, out_dim, bias=bias)
    if std == 0.0:
        nn.init.zeros_(layer.weight)
    else:
        nn.init.orthogonal_(layer.weight, gain=std)
    if bias:
        nn.init.constant_(layer.bias, bias_const)
    return layer


def _mlp(
    in_dim: int,
    hidden: int,
    num_layers: int,
    out_dim: int,
    activation: str,
    last_std: float,
    last_bias: bool,
    last_bias_const: float = 0.0,
) -> nn.Sequential:
    layers: list[nn.Module] = []
    width = in_dim
    for _ in range(num_layers):
        layers += [_layer(width, hidden, std=math.sqrt(2)), make_activation(activation)]
        width = hidden
    layers.append(_layer(width, out_dim, std=last_std, bias=last_bias, bias_const=last_bias_const))
    return nn.Sequential(*layers)


class KORRPolicy(PreTrainedPolicy):
    """A Koopman-guided Gaussian residual on a frozen LeRobot chunking policy (see the module docstring)."""

    config_class = KORRConfig
    name = "korr"

    def __init__(self, config: KORRConfig, **kwargs: Any) -> None:
        super().__init__(config)
        self.config: KORRConfig = config
        if not config.base_policy_path:
            raise ValueError(
                "KORRConfig.base_policy_path is required: a Hub repo id or local directory of a LeRobot "
                "diffusion-policy checkpoint "
                "(e.g. --policy.base_policy_path=outputs/train/dp/pretrained_model)"
            )
        embedded = getattr(config, "_embedded_base_dir", None)
        if embedded is not None:
            # A checkpoint saved with `embed_base=True` carries its base; the reference stays as provenance.
            base_dir = Path(embedded)
            _check_checkpoint_dir(base_dir, f"{config.base_policy_path} (embedded copy)")
        else:
            base_dir, commit = resolve_base_checkpoint(
                str(config.base_policy_path), config.base_policy_revision
            )
            if commit is not None:
                config.base_policy_revision = commit
            else:
                # Record an absolute path so the saved policy loads from any working directory.
                config.base_policy_path = str(base_dir)
                config.base_policy_revision = None
        self.base_dir = base_dir
        base_cfg = PreTrainedConfig.from_pretrained(base_dir)
        self._check_chunking(base_cfg)
        base_cfg.device = config.device
        base_cfg.pretrained_path = base_dir
        if config.base_num_inference_steps is not None:
            if not hasattr(base_cfg, "num_inference_steps"):
                raise ValueError(
                    f"base_num_inference_steps is set but the base policy ({base_cfg.type}) "
                    "has no inference steps"
                )
            base_cfg.num_inference_steps = config.base_num_inference_steps

        base = get_policy_class(base_cfg.type).from_pretrained(base_dir, config=base_cfg)
        self._check_base_weights(base, base_dir)
        base.eval()
        base.requires_grad_(False)
        self.base = base
        self.base_config = base_cfg
        self.base_preprocessor, self.base_postprocessor = make_pre_post_processors(
            base_cfg,
            pretrained_path=str(base_dir),
            preprocessor_overrides=_device_override(base_dir, str(config.device)),
        )

        self._check_features(base_cfg)
        state_keys = [k for k, ft in base_cfg.input_features.items() if ft.type in _STATE_LIKE]
        state_keys.sort(key=lambda k: k != OBS_STATE)
        if not state_keys:
            raise ValueError("the base policy has no state inputs; korr needs a state to condition on")
        self.state_keys: list[str] = state_keys
        self.base_input_keys: list[str] = list(base_cfg.input_features)
        self.state_dim = sum(math.prod(base_cfg.input_features[k].shape) for k in state_keys)
        self.action_dim = math.prod(base_cfg.output_features[ACTION].shape)
        self.n_action_steps = int(base_cfg.n_action_steps)
        self.n_obs_steps = int(getattr(base_cfg, "n_obs_steps", 1))
        self._base_takes_history = base_cfg.type in _HISTORY_BASE_TYPES

        self._build_networks()
        self._chunk: Tensor | None = None
        self._chunk_index: Tensor | None = None
        self._history: dict[str, Tensor] = {}
        self._fresh: Tensor | None = None
        self.reset()

    # ------------------------------------------------------------------ construction and checks

    @staticmethod
    def _check_chunking(base_cfg: PreTrainedConfig) -> None:
        n_action_steps = getattr(base_cfg, "n_action_steps", None)
        if not isinstance(n_action_steps, int) or n_action_steps < 1:
            raise ValueError(
                f"base policy type {base_cfg.type!r} is not a chunking policy (no positive n_action_steps)"
            )
        if base_cfg.type not in _HISTORY_BASE_TYPES and getattr(base_cfg, "n_obs_steps", 1) != 1:
            raise ValueError(f"a {base_cfg.type!r} base must use n_obs_steps=1, got {base_cfg.n_obs_steps}")
        if getattr(base_cfg, "temporal_ensemble_coeff", None) is not None:
            raise ValueError(
                "an ACT base with temporal ensembling does not execute chunks; korr needs chunks"
            )

    @staticmethod
    def _check_base_weights(base: nn.Module, base_dir: Path) -> None:
        stored = set(check_safetensors_file(base_dir / SAFETENSORS_SINGLE_FILE, "base policy weights"))
        params = dict(base.state_dict())
        # `save_model` drops aliases of shared tensors, so a name is only missing if its storage is too.
        stored_ptrs = {params[k].data_ptr() for k in stored if k in params}
        missing = [k for k, v in params.items() if k not in stored and v.data_ptr() not in stored_ptrs]
        if missing:
            raise ValueError(
                f"base policy weights {base_dir / SAFETENSORS_SINGLE_FILE} lack {len(missing)} tensors the "
                f"{type(base).__name__} needs (e.g. {missing[:3]}); the checkpoint does not match its config"
            )

    def _check_features(self, base_cfg: PreTrainedConfig) -> None:
        """Compare the data source's features (set by LeRobot's `make_policy`) with the base's."""
        provided_inputs = self.config.input_features or {}
        provided_outputs = self.config.output_features or {}
        base_action = base_cfg.output_features.get(ACTION)
        if base_action is None:
            raise ValueError("the base policy has no 'action' output feature")
        if ACTION in provided_outputs and tuple(provided_outputs[ACTION].shape) != tuple(base_action.shape):
            raise ValueError(
                f"action shape mismatch: the base policy outputs action of shape {tuple(base_action.shape)} "
                f"but the env/dataset expects {tuple(provided_outputs[ACTION].shape)}"
            )
        if provided_inputs:
            for key, ft in base_cfg.input_features.items():
                if key not in provided_inputs:
                    raise ValueError(
                        f"the base policy needs input {key!r} of shape {tuple(ft.shape)} but the env/dataset "
                        f"provides only {sorted(provided_inputs)}"
                    )
                if tuple(provided_inputs[key].shape) != tuple(ft.shape):
                    raise ValueError(
                        f"{key} shape mismatch: the base policy expects {tuple(ft.shape)} "
                        "but the env/dataset "
                        f"provides {tuple(provided_inputs[key].shape)}"
                    )
        # A korr policy's features are its base's (see KORRConfig._save_pretrained).
        self.config.input_features = {
            k: PolicyFeature(type=ft.type, shape=tuple(ft.shape)) for k, ft in base_cfg.input_features.items()
        }
        self.config.output_features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=base_action.shape)
        }

    def _build_networks(self) -> None:
        cfg = self.config
        if cfg.dynamics == "koopman":
            self.dynamics = KoopmanDynamics(
                self.state_dim,
                self.action_dim,
                cfg.obs_lift_dim,
                hidden_dims=tuple(cfg.lift_hidden_dims),
                parameterization=cfg.koopman_operator,
                init_std=cfg.koopman_init_std,
                max_spectral_norm=cfg.koopman_max_spectral_norm,
            )
            feature_dim = cfg.obs_lift_dim
        elif cfg.dynamics == "mlp":
            self.dynamics = MLPDynamics(self.state_dim, self.action_dim, cfg.mlp_dynamics_hidden_dim)
            feature_dim = self.state_dim
        else:
            self.dynamics = None
            feature_dim = self.state_dim + self.action_dim
        actor_in = feature_dim
        if cfg.goal_conditioned:
            actor_in += cfg.obs_lift_dim if cfg.dynamics == "koopman" else self.state_dim
            self.register_buffer("goal", torch.zeros(self.state_dim))
            self.register_buffer("goal_is_set", torch.zeros((), dtype=torch.bool))
        self.actor_mean = _mlp(
            actor_in,
            cfg.actor_hidden_size,
            cfg.actor_num_layers,
            self.action_dim,
            cfg.actor_activation,
            last_std=cfg.actor_last_layer_std,
            last_bias=cfg.actor_bias_on_last_layer,
        )
        log_std = torch.full((self.action_dim,), float(cfg.init_log_std))
        if cfg.learn_std:
            self.actor_log_std = nn.Parameter(log_std)
        else:
            self.register_buffer("actor_log_std", log_std)
        self.critic = _mlp(
            self.state_dim,
            cfg.critic_hidden_size,
            cfg.critic_num_layers,
            1,
            cfg.critic_activation,
            last_std=cfg.critic_last_layer_std,
            last_bias=True,
            last_bias_const=cfg.critic_last_layer_bias_const,
        )

    # ------------------------------------------------------------------ modes and parameter groups

    def train(self, mode: bool = True) -> KORRPolicy:
        super().train(mode)
        self.base.eval()  # the base is frozen: no dropout, no batch-norm updates, ever
        return self

    def actor_parameters(self) -> Iterator[nn.Parameter]:
        yield from self.actor_mean.parameters()
        if isinstance(self.actor_log_std, nn.Parameter):
            yield self.actor_log_std

    def critic_parameters(self) -> Iterator[nn.Parameter]:
        yield from self.critic.parameters()

    def dynamics_parameters(self) -> Iterator[nn.Parameter]:
        if self.dynamics is not None:
            yield from self.dynamics.parameters()

    def get_optim_params(self) -> Iterable[nn.Parameter]:
        # Offline (`lerobot-train`) training warm-starts the dynamics only; the residual needs online RL.
        if self.dynamics is None:
            raise ValueError(
                "dynamics='none' (ResiP) has no dynamics model to train offline; lerobot-train with "
                "--policy.type=korr needs --policy.dynamics=koopman or mlp"
            )
        return list(self.dynamics_parameters())

    # ------------------------------------------------------------------ observations and normalization

    def _check_observation(self, observation: dict[str, Tensor]) -> int:
        batch_size = None
        for key in self.base_input_keys:
            if key not in observation:
                raise KeyError(
                    f"observation lacks {key!r}, which the base policy needs; got keys {sorted(observation)}"
                )
            value = observation[key]
            expected = tuple(self.base_config.input_features[key].shape)
            if not isinstance(value, Tensor) or value.ndim != len(expected) + 1:
                shape = tuple(value.shape) if isinstance(value, Tensor) else type(value).__name__
                raise ValueError(f"{key} must be a batched tensor of shape (B, *{expected}), got {shape}")
            if tuple(value.shape[1:]) != expected:
                raise ValueError(
                    f"{key} shape mismatch: the base policy expects {expected} per env, "
                    f"got {tuple(value.shape[1:])}"
                )
            if batch_size is None:
                batch_size = value.shape[0]
            elif value.shape[0] != batch_size:
                raise ValueError(f"{key} has batch size {value.shape[0]}, other inputs have {batch_size}")
            if value.is_floating_point() and not bool(torch.isfinite(value).all()):
                bad = (~torch.isfinite(value)).flatten(1).any(dim=1).nonzero().flatten().tolist()
                raise ValueError(f"{key} contains NaN or infinite values (sub-envs {bad})")
        return int(batch_size)

    def _normalize_observation(self, observation: dict[str, Tensor]) -> dict[str, Tensor]:
        self._check_observation(observation)
        device = self._device()
        self._sync_preprocessor_device(device)
        raw = {k: observation[k].to(device) for k in self.base_input_keys}
        return self.base_preprocessor(raw)

    def _sync_preprocessor_device(self, device: torch.device) -> None:
        # The base pre-processor moves data to the device it was built for; after `policy.to(...)` it must
        # follow the policy instead (its normalizer moves its statistics to the data's device itself).
        if getattr(self, "_preprocessor_device", None) == device:
            return
        for step in self.base_preprocessor.steps:
            if isinstance(step, DeviceProcessorStep):
                step.device = str(device)
                step.__post_init__()
        self._preprocessor_device = device

    def _state_from_normalized(self, normalized: dict[str, Tensor], frame: int | None = None) -> Tensor:
        """Flat clipped state in `state_keys` order; `frame` picks one step of (B, T, D) inputs."""
        parts = [normalized[k] if frame is None else normalized[k][:, frame] for k in self.state_keys]
        x = torch.cat([p.flatten(start_dim=1).float() for p in parts], dim=-1)
        return x.clamp(-self.config.state_clip, self.config.state_clip)

    def _device(self) -> torch.device:
        return self.actor_log_std.device

    def state_vector(self, observation: dict[str, Tensor]) -> Tensor:
        """Raw batched observation -> normalized flat state x (B, state_dim) in `state_keys` order."""
        return self._state_from_normalized(self._normalize_observation(observation))

    @torch.no_grad()
    def base_action(self, observation: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """Raw batched observation -> normalized base action (B, A) from per-env chunk queues."""
        return self._pop_base_actions(self._normalize_observation(observation), noise)

    @torch.no_grad()
    def normalized_inputs(self, observation: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """(state_vector, base_action) of a raw observation with one pass of the base pre-processor."""
        normalized = self._normalize_observation(observation)
        return self._state_from_normalized(normalized), self._pop_base_actions(normalized, None)

    def unnormalize_action(self, a_norm: Tensor) -> Tensor:
        """Normalized action (B, A) -> raw env action with the base's own post-processor."""
        return self.base_postprocessor(a_norm)

    def normalize_action(self, a_raw: Tensor) -> Tensor:
        """Raw action (..., A) -> the base's normalized action space (the inverse of `unnormalize_action`)."""
        first_state = self.state_keys[0]
        placeholder = torch.zeros(
            (a_raw.shape[0], *self.base_config.input_features[first_state].shape), device=self._device()
        )
        normalized = self.base_preprocessor({first_state: placeholder, ACTION: a_raw.to(self._device())})
        return normalized[ACTION]

    # ------------------------------------------------------------------ per-env chunk queues

    def reset(self, env_ids: Sequence[int] | Tensor | None = None) -> None:
        """Clear the chunk queues and observation histories of all sub-envs, or of `env_ids` only."""
        if env_ids is None or self._chunk_index is None:
            self._chunk = None
            self._chunk_index = None
            self._history = {}
            self._fresh = None
            return
        ids = torch.as_tensor(env_ids, dtype=torch.long).flatten().to(self._chunk_index.device)
        if ids.numel() and (ids.min() < 0 or ids.max() >= self._chunk_index.shape[0]):
            raise IndexError(f"env_ids {ids.tolist()} out of range for {self._chunk_index.shape[0]} sub-envs")
        self._chunk_index[ids] = self.n_action_steps
        self._fresh[ids] = True

    def _update_history(self, normalized: dict[str, Tensor], batch_size: int, device: torch.device) -> None:
        if self._chunk is None or self._chunk.shape[0] != batch_size or self._chunk.device != device:
            self._chunk = torch.zeros(batch_size, self.n_action_steps, self.action_dim, device=device)
            self._chunk_index = torch.full(
                (batch_size,), self.n_action_steps, dtype=torch.long, device=device
            )
            self._fresh = torch.ones(batch_size, dtype=torch.bool, device=device)
            self._history = {}
        if not self._base_takes_history:
            self._history = {k: normalized[k] for k in self.base_input_keys}
            self._fresh.zero_()
            return
        fresh = self._fresh
        for key in self.base_input_keys:
            current = normalized[key]
            previous = self._history.get(key)
            if self.n_obs_steps == 1:
                history = current.unsqueeze(1)
            elif previous is None:
                history = current.unsqueeze(1).expand(-1, self.n_obs_steps, *current.shape[1:]).clone()
            else:
                history = torch.cat([previous[:, 1:], current.unsqueeze(1)], dim=1)
                # A sub-env that just reset starts its history with copies of its first observation (as
                # LeRobot's `populate_queues` does), not with the previous episode's frames.
                if bool(fresh.any()):
                    history[fresh] = current[fresh].unsqueeze(1).expand_as(history[fresh])
            self._history[key] = history
        self._fresh.zero_()

    def _base_chunk(self, inputs: dict[str, Tensor], noise: Tensor | None) -> Tensor:
        """Normalized base action chunk (b, n_action_steps, A) for normalized observation inputs."""
        kwargs = {"noise": noise} if noise is not None else {}
        chunk = self.base.predict_action_chunk(dict(inputs), **kwargs)
        if chunk.ndim != 3 or chunk.shape[1] < self.n_action_steps:
            raise RuntimeError(
                f"the base policy returned a chunk of shape {tuple(chunk.shape)}, expected "
                f"(B, >= {self.n_action_steps}, {self.action_dim})"
            )
        return chunk[:, : self.n_action_steps].float()

    def _pop_base_actions(self, normalized: dict[str, Tensor], noise: Tensor | None) -> Tensor:
        batch_size = normalized[self.state_keys[0]].shape[0]
        device = normalized[self.state_keys[0]].device
        self._update_history(normalized, batch_size, device)
        need = self._chunk_index >= self.n_action_steps
        if bool(need.any()):
            rows = need.nonzero().flatten()
            inputs = {k: v[rows] for k, v in self._history.items()}
            sub_noise = noise[rows] if noise is not None else None
            self._chunk[rows] = self._base_chunk(inputs, sub_noise)
            self._chunk_index[rows] = 0
        actions = self._chunk[torch.arange(batch_size, device=device), self._chunk_index]
        self._chunk_index += 1
        return actions

    # ------------------------------------------------------------------ residual actor, critic, dynamics

    def set_goal(self, observation: dict[str, Tensor] | Tensor) -> None:
        """Set the goal for a goal-conditioned residual: a raw observation (batch of 1) or a normalized x."""
        if not self.config.goal_conditioned:
            raise ValueError("set_goal needs a policy built with goal_conditioned=True")
        x = observation if isinstance(observation, Tensor) else self.state_vector(observation)
        x = x.reshape(-1, self.state_dim)
        if x.shape[0] != 1:
            raise ValueError(f"the goal must be a single state, got {x.shape[0]}")
        if not bool(torch.isfinite(x).all()):
            raise ValueError("the goal state contains NaN or infinite values")
        self.goal.copy_(x[0].detach())
        self.goal_is_set.fill_(True)

    def imagine(self, x: Tensor, a: Tensor) -> Tensor:
        """What the actor conditions on: z' (koopman), x' (mlp) or [x, a] (none)."""
        if self.dynamics is None:
            return torch.cat([x, a], dim=-1)
        return self.dynamics.imagine(x, a)

    def actor_input(self, x: Tensor, a_base: Tensor) -> Tensor:
        features = self.imagine(x, a_base)
        if self.config.detach_dynamics_from_rl:
            features = features.detach()
        if self.config.goal_conditioned:
            if not bool(self.goal_is_set):
                raise RuntimeError(
                    "goal_conditioned=True but no goal was set; call policy.set_goal(...) first"
                )
            goal = self.goal.unsqueeze(0)
            if self.config.dynamics == "koopman":
                # The imagined latent lives in the lifted space, so the goal is compared there too.
                goal = self.dynamics.lift(goal)
                if self.config.detach_dynamics_from_rl:
                    goal = goal.detach()
            features = torch.cat([features, goal.expand(features.shape[0], -1)], dim=-1)
        return features

    def get_action_and_value(
        self,
        x: Tensor,
        a_base: Tensor,
        residual: Tensor | None = None,
        deterministic: bool = False,
    ) -> KORRActionValue:
        mean = self.actor_mean(self.actor_input(x, a_base))
        # Argument validation costs more than the tiny MLPs around it; the inputs are ours.
        dist = Normal(mean, self.actor_log_std.exp().expand_as(mean), validate_args=False)
        if residual is None:
            residual = mean if deterministic else dist.sample()
        return KORRActionValue(
            residual=residual,
            log_prob=dist.log_prob(residual).sum(dim=-1),
            entropy=dist.entropy().sum(dim=-1),
            value=self.critic(x).squeeze(-1),
            mean=mean,
        )

    def get_value(self, x: Tensor) -> Tensor:
        return self.critic(x).squeeze(-1)

    def executed_action(self, a_base: Tensor, residual: Tensor) -> Tensor:
        return a_base + self.config.action_scale * residual

    def dynamics_loss(self, x: Tensor, a_exe: Tensor, x_next: Tensor, mask: Tensor | None = None) -> Tensor:
        if self.dynamics is None:
            return torch.zeros((), device=x.device)
        return self.dynamics.loss(x, a_exe, x_next, mask)

    # ------------------------------------------------------------------ LeRobot policy interface

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """Raw batched observation -> raw action (B, A): base step + residual, unnormalized by the base."""
        normalized = self._normalize_observation(batch)
        x = self._state_from_normalized(normalized)
        a_base = self._pop_base_actions(normalized, noise)
        return self.unnormalize_action(self.executed_action(a_base, self._execution_residual(x, a_base)))

    def _execution_residual(self, x: Tensor, a_base: Tensor) -> Tensor:
        # Only the actor runs per executed step: no critic, no distribution object.
        mean = self.actor_mean(self.actor_input(x, a_base))
        if self.config.deterministic_eval:
            return mean
        return mean + self.actor_log_std.exp() * torch.randn_like(mean)

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """Raw observation -> raw action chunk (B, n_action_steps, A), without touching the queues.

        Every step of the base chunk gets the residual computed at the current state (the future states
        are unknown); `select_action` recomputes it at each executed step instead.
        """
        normalized = self._normalize_observation(batch)
        x = self._state_from_normalized(normalized)
        inputs = {k: normalized[k] for k in self.base_input_keys}
        if self._base_takes_history:
            inputs = {k: v.unsqueeze(1).expand(-1, self.n_obs_steps, *v.shape[1:]) for k, v in inputs.items()}
        chunk = self._base_chunk(inputs, noise)
        batch_size, steps, _ = chunk.shape
        flat_base = chunk.reshape(batch_size * steps, -1)
        flat_x = x.repeat_interleave(steps, dim=0)
        executed = self.executed_action(flat_base, self._execution_residual(flat_x, flat_base))
        return self.unnormalize_action(executed).reshape(batch_size, steps, -1)

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        """Offline dynamics loss on dataset transitions (x_t, a_t, x_{t+1}) for `lerobot-train`.

        Expects the frames `observation_delta_indices=[0, 1]` and `action_delta_indices=[0]` select:
        state-like keys of shape (B, 2, D), `action` (B, 1, A) or (B, A), and `*_is_pad` masks.
        """
        if self.dynamics is None:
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
        device = self._device()
        self._sync_preprocessor_device(device)
        normalized = self.base_preprocessor(
            {**{k: v.to(device) for k, v in raw.items()}, ACTION: action.to(device)}
        )
        x = self._state_from_normalized(normalized, frame=0)
        x_next = self._state_from_normalized(normalized, frame=1)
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
        source = self.state_dict() if state_dict is None else state_dict
        return {k: v.detach().contiguous().cpu() for k, v in source.items() if not k.startswith("base.")}

    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        """Write the config (with the pinned base reference), the korr weights (no base) and processors."""
        save_directory = Path(save_directory)
        self.config._save_pretrained(save_directory)
        save_file(
            self._own_state_dict(state_dict),
            str(save_directory / SAFETENSORS_SINGLE_FILE),
            metadata={"format": "pt", "korr_base": self._base_reference()},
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
        """Load a korr policy; its base is rebuilt from the (pinned) reference in its config."""
        model_id = str(pretrained_name_or_path)
        if os.path.isdir(model_id):
            weights = Path(model_id) / SAFETENSORS_SINGLE_FILE
            if not weights.is_file():
                raise FileNotFoundError(
                    f"{model_id} has no {SAFETENSORS_SINGLE_FILE}; is it a korr checkpoint?"
                )
        else:
            hub_kwargs = {
                k: kwargs[k]
                for k in ("revision", "cache_dir", "force_download", "token", "local_files_only")
                if kwargs.get(k) is not None
            }
            weights = Path(hf_hub_download(repo_id=model_id, filename=SAFETENSORS_SINGLE_FILE, **hub_kwargs))
        # Fail on a corrupt file before the (possibly expensive) base policy is built.
        check_safetensors_file(weights, "korr policy weights")
        config = kwargs.pop("config", None)
        if config is None:
            config_kwargs = {k: v for k, v in kwargs.items() if k in _CONFIG_KWARGS}
            config = PreTrainedConfig.from_pretrained(pretrained_name_or_path, **config_kwargs)
        if getattr(config, "embed_base", False):
            if os.path.isdir(model_id):
                embedded = Path(model_id) / EMBEDDED_BASE_DIR
            else:
                snapshot = snapshot_download(
                    repo_id=model_id, allow_patterns=[f"{EMBEDDED_BASE_DIR}/*"], **hub_kwargs
                )
                embedded = Path(snapshot) / EMBEDDED_BASE_DIR
            if not embedded.is_dir():
                raise FileNotFoundError(
                    f"{model_id} was saved with embed_base=True but has no {EMBEDDED_BASE_DIR}/ directory"
                )
            config._embedded_base_dir = embedded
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
        model.load_state_dict(state, strict=False)
        return model

    def _base_reference(self) -> str:
        path, revision = self.config.base_policy_path, self.config.base_policy_revision
        return f"{path}@{revision}" if revision else str(path)

    def _base_is_on_hub(self) -> bool:
        return (
            self.config.base_policy_revision is not None
            and not Path(str(self.config.base_policy_path)).is_dir()
        )

    def make_model_card(
        self,
        env_type: str | None = None,
        task: str | None = None,
        success_rates: dict[str, float] | None = None,
        n_episodes: int | None = None,
        dataset_repo_id: str | None = None,
        notes: str | None = None,
    ) -> ModelCard:
        """A model card naming the base (pinned), the env and task, and the measured success rates."""
        cfg = self.config
        base_line = f"`{cfg.base_policy_path}`"
        if cfg.base_policy_revision:
            base_line += f" at revision `{cfg.base_policy_revision}`"
        tags = sorted({"lerobot", "robotics", "korr", "residual-rl", "koopman", *(cfg.tags or [])})
        meta = [
            "---",
            "library_name: lerobot",
            "pipeline_tag: robotics",
            f"license: {cfg.license or 'apache-2.0'}",
        ]
        meta.append("tags:")
        meta += [f"- {tag}" for tag in tags]
        if self._base_is_on_hub():
            meta.append(f"base_model: {cfg.base_policy_path}")
        if dataset_repo_id:
            meta.append(f"datasets: {dataset_repo_id}")
        meta.append("---")
        method = {"koopman": "KORR (Koopman-guided residual)", "none": "ResiP", "mlp": "ResiP + MLP dynamics"}
        lines = [
            "",
            f"# {method[cfg.dynamics]} residual policy (`korr`)",
            "",
            "A residual refinement of a frozen LeRobot chunking policy, trained with online RL. Only the",
            "residual actor, critic and dynamics are stored here; the base is rebuilt from the reference",
            "below.",
            "",
            f"- **Base policy:** {base_line} ({self.base_config.type}, {self.n_action_steps}-step chunks)",
            f"- **Environment:** `{env_type or 'unspecified'}`",
            f"- **Task:** `{task or 'unspecified'}`",
            f"- **Dynamics:** `{cfg.dynamics}`"
            + (
                f" (lift dim {cfg.obs_lift_dim}, A `{cfg.koopman_operator}`)"
                if cfg.dynamics == "koopman"
                else ""
            ),
            f"- **Residual scale:** {cfg.action_scale} (base's normalized action space), "
            f"log std {cfg.init_log_std}",
            "",
            "## Measured success rates",
            "",
        ]
        if success_rates:
            header = (
                "| policy | success rate |"
                if n_episodes is None
                else f"| policy | success rate ({n_episodes} episodes) |"
            )
            lines += [header, "|---|---|"]
            lines += [f"| {name} | {100.0 * float(rate):.1f}% |" for name, rate in success_rates.items()]
        else:
            lines.append("Not measured.")
        lines += [
            "",
            "## Usage",
            "",
            "```bash",
            f"lerobot-eval --policy.path=<this repo> --env.type={env_type or '<env>'}"
            + (f" --env.task={task}" if task else ""),
            "```",
        ]
        if notes:
            lines += ["", notes]
        return ModelCard("\n".join(meta + lines) + "\n")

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

    def push_to_hub(
        self,
        repo_id: str,
        *,
        commit_message: str | None = None,
        private: bool | None = None,
        token: str | None = None,
        branch: str | None = None,
        create_pr: bool | None = None,
        allow_patterns: list[str] | str | None = None,
        ignore_patterns: list[str] | str | None = None,
        delete_patterns: list[str] | str | None = None,
        card_kwargs: dict[str, Any] | None = None,
    ) -> str:
        """Upload the korr checkpoint (config, weights, processors) and a model card in one commit.

        `card_kwargs` are `make_model_card`'s: env_type, task, success_rates, n_episodes, dataset_repo_id.
        """
        if not self._base_is_on_hub() and not self.config.embed_base:
            logger.warning(
                "pushing a korr policy whose base is the local directory %s: others cannot load it unless "
                "they have the same path; push the base to the Hub and refine that, or set embed_base=True",
                self.config.base_policy_path,
            )
        api = HfApi(token=token)
        repo_id = api.create_repo(repo_id=repo_id, private=private, exist_ok=True).repo_id
        with TemporaryDirectory(ignore_cleanup_errors=True) as tmp:
            folder = Path(tmp) / "korr"
            self.save_pretrained(folder)
            self.make_model_card(**(card_kwargs or {})).save(str(folder / "README.md"))
            return api.upload_folder(
                repo_id=repo_id,
                repo_type="model",
                folder_path=folder,
                commit_message=commit_message or "Upload korr residual policy",
                revision=branch,
                create_pr=create_pr,
                allow_patterns=allow_patterns,
                ignore_patterns=ignore_patterns,
                delete_patterns=delete_patterns,
            )
