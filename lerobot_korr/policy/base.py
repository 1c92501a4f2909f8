"""The frozen base policy of `korr`: finding a LeRobot chunking checkpoint, loading it, and running it.

Finding a base (`find_base`): a reference is a local checkpoint folder, a Hub repo id (pinned to the commit it
was loaded at), or, for a `korr` save made with `embed_base=True`, the copy under `<save>/base/`. A saved
`korr` policy records a local base relative to its own folder (`portable_reference`, e.g.
`../../policies/dp_one_leg_low`), and a relative reference read from a save is resolved against that save's
folder, never the working directory, so a save and its base can move together (a clone, another machine).

Running a base (`FrozenBase`): the checkpoint is loaded with LeRobot's own factory and saved processors,
frozen, and stepped per sub-env: each sub-env has its own chunk queue and observation history, a sub-env
whose queue is empty gets a fresh chunk (the base runs batched over those sub-envs only), and `reset(env_ids)`
restarts single sub-envs. Everything it returns lives in the base's normalized spaces.
"""

from __future__ import annotations

import copy
import json
import math
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import huggingface_hub.constants as hub_constants
import torch
from diffusers import DPMSolverMultistepScheduler
from huggingface_hub import snapshot_download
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
from lerobot.processor import DeviceProcessorStep
from lerobot.utils.constants import (
    ACTION,
    OBS_STATE,
    POLICY_POSTPROCESSOR_DEFAULT_NAME,
    POLICY_PREPROCESSOR_DEFAULT_NAME,
)
from safetensors import SafetensorError, safe_open
from torch import Tensor, nn

from lerobot_korr.policy.base_runtime import use_runtime

# The samplers a diffusion base can run with on its own weights, and those whose step adds no noise (so a
# fixed starting noise makes the chunk a function of the observation history).
NOISE_SCHEDULERS = ("DDPM", "DDIM", "DPMSolver++")
DETERMINISTIC_NOISE_SCHEDULERS = ("DDIM", "DPMSolver++")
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


# ---------------------------------------------------------------------------------------------------------
# Finding a base


@dataclass(frozen=True)
class BaseSource:
    """Where a base checkpoint was found.

    directory: the local checkpoint folder the base loads from (a Hub snapshot for a Hub base).
    reference: the base as a config records it in memory: an absolute local path or a Hub repo id.
    revision: the Hub commit a Hub base is pinned to; None for a local base.
    embedded: loaded from the copy a `korr` save keeps under `base/` (the reference is then provenance only).
    """

    directory: Path
    reference: str
    revision: str | None
    embedded: bool = False

    @property
    def on_hub(self) -> bool:
        return self.revision is not None


def _looks_like_local_path(reference: str) -> bool:
    return (
        reference.startswith(("/", "./", "../", "~", "."))
        or reference.count("/") > 1
        or "\\" in reference
        or Path(reference).suffix in (".json", ".safetensors")
    )


def _local_candidate(reference: str, anchor: Path | None) -> Path:
    path = Path(reference).expanduser()
    return anchor / path if anchor is not None and not path.is_absolute() else path


def _where(reference: str, candidate: Path, anchor: Path | None) -> str:
    """Where a local reference was looked for, for error messages."""
    if Path(reference).expanduser().is_absolute():
        return str(candidate)
    if anchor is not None:
        return f"{candidate.resolve()} (relative to the korr save {anchor})"
    return f"{candidate.resolve()} (relative to the working directory)"


def find_base(
    reference: str,
    revision: str | None = None,
    *,
    relative_to: str | Path | None = None,
    embedded: str | Path | None = None,
) -> BaseSource:
    """Resolve a base reference to a checked local checkpoint folder.

    reference: a local folder or a Hub repo id. A relative folder is taken relative to `relative_to` (the
        folder of the `korr` save the reference was read from) when given, else to the working directory.
    revision: the Hub revision to fetch; the commit it resolves to is returned, so it can be pinned.
        Ignored for local folders.
    embedded: the copy of the base a `korr` save made with `embed_base=True` carries; it is loaded instead
        and `reference` is kept as provenance.

    A Hub repo is fetched with `snapshot_download` (which honours `HF_HUB_OFFLINE=1` by serving the cache);
    the snapshot directory is named after the commit, which is what gets pinned.
    """
    anchor = Path(relative_to).resolve() if relative_to is not None else None
    candidate = _local_candidate(reference, anchor)
    if embedded is not None:
        directory = Path(embedded)
        _check_checkpoint_dir(directory, f"{reference} (embedded copy)")
        local = revision is None and _looks_like_local_path(reference)
        provenance = str(candidate.resolve()) if local else reference
        return BaseSource(directory=directory, reference=provenance, revision=revision, embedded=True)
    if candidate.is_dir():
        _check_checkpoint_dir(candidate, reference)
        resolved = candidate.resolve()
        return BaseSource(directory=resolved, reference=str(resolved), revision=None)
    if candidate.exists():
        raise BaseCheckpointError(
            f"base_policy_path {reference!r} is a file, not a LeRobot checkpoint directory "
            f"({_where(reference, candidate, anchor)})"
        )
    if _looks_like_local_path(reference):
        raise BaseCheckpointError(
            f"base_policy_path {reference!r} does not exist: looked in {_where(reference, candidate, anchor)}"
        )
    try:
        validate_repo_id(reference)
    except HFValidationError as e:
        raise BaseCheckpointError(
            f"base_policy_path {reference!r} is neither an existing directory nor a valid Hub repo id "
            f"(looked in {_where(reference, candidate, anchor)})"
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
            f"base policy {where!r} is not a local directory "
            f"(looked in {_where(reference, candidate, anchor)}) and could not be fetched from the Hub "
            f"(endpoint {hub_constants.ENDPOINT}, "
            f"cache {hub_constants.HF_HUB_CACHE}, offline={hub_constants.HF_HUB_OFFLINE}): {e}"
        ) from e
    except HfHubHTTPError as e:
        raise BaseCheckpointError(f"fetching base policy {reference!r} from the Hub failed: {e}") from e
    _check_checkpoint_dir(snapshot, reference)
    commit = snapshot.name if _COMMIT_RE.match(snapshot.name) else revision
    return BaseSource(directory=snapshot, reference=reference, revision=commit)


def embedded_base_dir(korr_dir: Path, what: str) -> Path:
    """The `base/` folder of a `korr` save made with `embed_base=True`; `what` names the save in errors."""
    embedded = Path(korr_dir) / EMBEDDED_BASE_DIR
    if not embedded.is_dir():
        raise FileNotFoundError(
            f"{what} was saved with embed_base=True but has no {EMBEDDED_BASE_DIR}/ directory"
        )
    return embedded


def portable_reference(reference: str, save_directory: str | Path) -> str:
    """The base reference to write into a `korr` save in `save_directory`.

    An absolute local folder becomes a path relative to the save (`./base`, `../../policies/dp`), so a save
    and its base can move together; Hub repo ids (and anything else) are kept as they are.
    """
    path = Path(reference)
    if not path.is_absolute():
        return reference
    try:
        relative = Path(os.path.relpath(path.resolve(), Path(save_directory).resolve())).as_posix()
    except ValueError:  # no relative path between them (different drives on Windows)
        return reference
    return relative if relative.startswith("../") or relative == ".." else f"./{relative}"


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


# ---------------------------------------------------------------------------------------------------------
# Loading and running a base


def _device_override(directory: Path, device: str) -> dict[str, Any]:
    # A base trained on a GPU saved `device: cuda` in its pre-processor; run it where the korr policy runs.
    steps = json.loads((directory / f"{POLICY_PREPROCESSOR_DEFAULT_NAME}.json").read_text()).get("steps", [])
    if any(step.get("registry_name") == "device_processor" for step in steps):
        return {"device_processor": {"device": device}}
    return {}


def _check_chunking(config: PreTrainedConfig) -> None:
    n_action_steps = getattr(config, "n_action_steps", None)
    if not isinstance(n_action_steps, int) or n_action_steps < 1:
        raise ValueError(
            f"base policy type {config.type!r} is not a chunking policy (no positive n_action_steps)"
        )
    if config.type not in _HISTORY_BASE_TYPES and getattr(config, "n_obs_steps", 1) != 1:
        raise ValueError(f"a {config.type!r} base must use n_obs_steps=1, got {config.n_obs_steps}")
    if getattr(config, "temporal_ensemble_coeff", None) is not None:
        raise ValueError("an ACT base with temporal ensembling does not execute chunks; korr needs chunks")


def _check_weights(policy: nn.Module, directory: Path) -> None:
    stored = set(check_safetensors_file(directory / SAFETENSORS_SINGLE_FILE, "base policy weights"))
    params = dict(policy.state_dict())
    # `save_model` drops aliases of shared tensors, so a name is only missing if its storage is too.
    stored_ptrs = {params[k].data_ptr() for k in stored if k in params}
    missing = [k for k, v in params.items() if k not in stored and v.data_ptr() not in stored_ptrs]
    if missing:
        raise ValueError(
            f"base policy weights {directory / SAFETENSORS_SINGLE_FILE} lack {len(missing)} tensors the "
            f"{type(policy).__name__} needs (e.g. {missing[:3]}); the checkpoint does not match its config"
        )


class _ClippedDPMSolver(DPMSolverMultistepScheduler):
    """DPM-Solver++ whose x0 prediction is clipped to [-r, r] at every step, as DDPM's and DDIM's
    `clip_sample` do for the base in training and in LeRobot's sampling. diffusers' own `thresholding` is
    dynamic (it divides by a per-sample quantile when that exceeds 1), which is another function."""

    clip_range: float = 1.0

    def _threshold_sample(self, sample: Tensor) -> Tensor:
        return sample.clamp(-self.clip_range, self.clip_range)


def dpm_solver_scheduler(config: PreTrainedConfig) -> DPMSolverMultistepScheduler:
    """diffusers' multistep DPM-Solver++ (2nd order, deterministic) on a diffusion base's own training
    schedule: its beta schedule, prediction type and x0 clipping, so it samples the same weights."""
    if config.num_inference_steps is not None and config.num_inference_steps >= config.num_train_timesteps:
        # Its step divides by the log-SNR gap between neighbouring timesteps; at every training timestep of
        # a capped cosine schedule that gap at the top is degenerate and the chunk comes out NaN.
        raise ValueError(
            f"base_noise_scheduler='DPMSolver++' needs base_num_inference_steps below the base's "
            f"{config.num_train_timesteps} training timesteps, got {config.num_inference_steps}"
        )
    scheduler = _ClippedDPMSolver(
        num_train_timesteps=config.num_train_timesteps,
        beta_start=config.beta_start,
        beta_end=config.beta_end,
        beta_schedule=config.beta_schedule,
        prediction_type=config.prediction_type,
        algorithm_type="dpmsolver++",
        solver_order=2,
        thresholding=bool(config.clip_sample),
        # LeRobot's DDPM and DDIM space their timesteps "leading" (diffusers' default for both); the same
        # spacing here, which also came nearer DDIM at all 100 timesteps than "linspace" did
        # (results/bench_base_samplers_2core.txt).
        timestep_spacing="leading",
    )
    scheduler.clip_range = float(config.clip_sample_range)
    return scheduler


class FrozenBase(nn.Module):
    """A LeRobot chunking policy, frozen and run per sub-env in its own normalized spaces.

        normalize(observation) -> dict      raw batched observation -> normalized base inputs (checked)
        actions(normalized, noise) -> (B, A) the next normalized action of every sub-env's chunk queue
        chunk(normalized, noise) -> (B, n_action_steps, A)   a fresh chunk, the queues untouched
        state(normalized, frame) -> (B, state_dim)           the state-like inputs, flat, `state_keys` order
        unnormalize(action) / normalize_action(action)       the base's own action post-/pre-processing
        reset(env_ids)                                       restart the queues of all or some sub-envs
        queue_state() / set_queue_state(state)              swap all sub-envs' queues (groups of envs)
        chunk_request(normalized) / provide_chunk(rows, chunk)   the next `actions` call's base query,
                                                             to compute elsewhere (another thread)

    `policy` is the LeRobot policy itself (eval mode, no gradients, ever), `config` its config, and
    `preprocessor` / `postprocessor` the processors saved with it.
    """

    def __init__(
        self,
        directory: Path,
        device: str,
        num_inference_steps: int | None = None,
        noise_scheduler: str | None = None,
        initial_noise: str = "random",
        noise_seed: int = 0,
        runtime: str = "eager",
    ) -> None:
        """`num_inference_steps` and `noise_scheduler` ("DDPM", "DDIM" or "DPMSolver++", see
        `NOISE_SCHEDULERS`) override a diffusion base's sampler on the same weights; `initial_noise="fixed"`
        starts every chunk from one noise tensor drawn with `noise_seed` and "zero" from zeros (both
        deterministic with DDIM or DPM-Solver++), "random" from fresh noise as LeRobot does. `runtime` is how
        the denoiser runs (`base_runtime.BASE_RUNTIME_CHOICES`)."""
        super().__init__()
        directory = Path(directory)
        config = PreTrainedConfig.from_pretrained(directory)
        _check_chunking(config)
        config.device = device
        config.pretrained_path = directory
        overrides = (("num_inference_steps", num_inference_steps), ("noise_scheduler_type", noise_scheduler))
        for name, value in overrides:
            if value is not None and not hasattr(config, name):
                raise ValueError(
                    f"base_{name.removesuffix('_type')} is set but the base policy ({config.type}) "
                    f"has no {name}"
                )
        if noise_scheduler is not None and noise_scheduler not in NOISE_SCHEDULERS:
            raise ValueError(
                f"base_noise_scheduler must be one of {NOISE_SCHEDULERS}, got {noise_scheduler!r}"
            )
        if num_inference_steps is not None:
            config.num_inference_steps = num_inference_steps
        sampler = noise_scheduler or getattr(config, "noise_scheduler_type", None)
        if initial_noise not in ("random", "fixed", "zero"):
            raise ValueError(f"base_initial_noise must be 'random', 'fixed' or 'zero', got {initial_noise!r}")
        if initial_noise != "random" and sampler not in DETERMINISTIC_NOISE_SCHEDULERS:
            raise ValueError(
                f"base_initial_noise={initial_noise!r} needs a DDIM sampler or DPMSolver++ (a deterministic "
                f"one), but the base ({config.type}) samples with {sampler!r}: "
                "pass base_noise_scheduler='DDIM' or 'DPMSolver++'"
            )
        # LeRobot builds only its own two schedulers (and its config refuses others), so DPM-Solver++ is
        # swapped in after loading; the config keeps the name so that `base_config` says what runs.
        if noise_scheduler in ("DDPM", "DDIM"):
            config.noise_scheduler_type = noise_scheduler

        policy = get_policy_class(config.type).from_pretrained(directory, config=config)
        _check_weights(policy, directory)
        if noise_scheduler == "DPMSolver++":
            policy.diffusion.noise_scheduler = dpm_solver_scheduler(config)
            config.noise_scheduler_type = noise_scheduler
        policy.eval()
        policy.requires_grad_(False)
        self.policy = policy
        self.runtime = "eager"
        self.use_runtime(runtime)
        self.config = config
        self.directory = directory
        self.preprocessor, self.postprocessor = make_pre_post_processors(
            config,
            pretrained_path=str(directory),
            preprocessor_overrides=_device_override(directory, str(device)),
        )
        # Follows `.to(...)` without being saved, so the base's device is known without a parameter scan.
        self.register_buffer("_device_probe", torch.empty(0), persistent=False)

        action = config.output_features.get(ACTION)
        if action is None:
            raise ValueError("the base policy has no 'action' output feature")
        state_keys = [k for k, ft in config.input_features.items() if ft.type in _STATE_LIKE]
        state_keys.sort(key=lambda k: k != OBS_STATE)
        if not state_keys:
            raise ValueError("the base policy has no state inputs; korr needs a state to condition on")
        self.state_keys: list[str] = state_keys
        self.input_keys: list[str] = list(config.input_features)
        self.state_dim = sum(math.prod(config.input_features[k].shape) for k in state_keys)
        self.action_dim = math.prod(action.shape)
        self.n_action_steps = int(config.n_action_steps)
        self.n_obs_steps = int(getattr(config, "n_obs_steps", 1))
        self.takes_history = config.type in _HISTORY_BASE_TYPES
        # One starting noise for every chunk (horizon, A), or None for LeRobot's fresh draw per chunk.
        self.fixed_noise: Tensor | None = None
        if initial_noise == "fixed":
            generator = torch.Generator().manual_seed(int(noise_seed))
            self.fixed_noise = torch.randn(int(config.horizon), self.action_dim, generator=generator)
        elif initial_noise == "zero":
            self.fixed_noise = torch.zeros(int(config.horizon), self.action_dim)

        self._chunk: Tensor | None = None
        self._chunk_index: Tensor | None = None
        self._history: dict[str, Tensor] = {}
        self._fresh: Tensor | None = None
        self._preprocessor_device: torch.device | None = None
        # Which sub-envs' last `actions` call started a new chunk (held exploration noise follows it).
        self.chunk_started: Tensor | None = None
        # A chunk computed elsewhere for the next `actions` call (`provide_chunk`): (rows, chunk).
        self._provided: tuple[Tensor, Tensor] | None = None
        self.reset()

    def train(self, mode: bool = True) -> FrozenBase:
        super().train(mode)
        self.policy.eval()  # frozen: no dropout, no batch-norm updates, ever
        return self

    @property
    def device(self) -> torch.device:
        return self._device_probe.device

    def use_runtime(self, runtime: str) -> None:
        """Run the denoiser eagerly or as a TorchScript graph of the same weights (`base_runtime.py`)."""
        use_runtime(self.policy, runtime)
        self.runtime = runtime

    # ------------------------------------------------------------------ features

    def check_features(
        self, inputs: dict[str, PolicyFeature] | None, outputs: dict[str, PolicyFeature] | None
    ) -> None:
        """Compare a data source's features (an env's or a dataset's) with the base's; empty means unknown."""
        inputs, outputs = inputs or {}, outputs or {}
        action = self.config.output_features[ACTION]
        if ACTION in outputs and tuple(outputs[ACTION].shape) != tuple(action.shape):
            raise ValueError(
                f"action shape mismatch: the base policy outputs action of shape {tuple(action.shape)} "
                f"but the env/dataset expects {tuple(outputs[ACTION].shape)}"
            )
        if not inputs:
            return
        for key, ft in self.config.input_features.items():
            if key not in inputs:
                raise ValueError(
                    f"the base policy needs input {key!r} of shape {tuple(ft.shape)} but the env/dataset "
                    f"provides only {sorted(inputs)}"
                )
            if tuple(inputs[key].shape) != tuple(ft.shape):
                raise ValueError(
                    f"{key} shape mismatch: the base policy expects {tuple(ft.shape)} but the env/dataset "
                    f"provides {tuple(inputs[key].shape)}"
                )

    def features(self) -> tuple[dict[str, PolicyFeature], dict[str, PolicyFeature]]:
        """Copies of the base's (input, output) features."""
        inputs = {
            k: PolicyFeature(type=ft.type, shape=tuple(ft.shape))
            for k, ft in self.config.input_features.items()
        }
        outputs = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=self.config.output_features[ACTION].shape)
        }
        return inputs, outputs

    # ------------------------------------------------------------------ normalization

    def _check_observation(self, observation: dict[str, Tensor]) -> int:
        batch_size = None
        for key in self.input_keys:
            if key not in observation:
                raise KeyError(
                    f"observation lacks {key!r}, which the base policy needs; got keys {sorted(observation)}"
                )
            value = observation[key]
            expected = tuple(self.config.input_features[key].shape)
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

    def preprocess(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """The base's own pre-processor on the base's device, unchecked (any leading dims, `action` too)."""
        device = self.device
        if self._preprocessor_device != device:
            # The pre-processor moves data to the device it was built for; after `.to(...)` it must follow the
            # policy instead (its normalizer moves its statistics to the data's device itself).
            for step in self.preprocessor.steps:
                if isinstance(step, DeviceProcessorStep):
                    step.device = str(device)
                    step.__post_init__()
            self._preprocessor_device = device
        return self.preprocessor({k: v.to(device) for k, v in batch.items()})

    def normalize(self, observation: dict[str, Tensor]) -> dict[str, Tensor]:
        """Raw batched observation (keys as `preprocess_observation` makes them) -> normalized inputs."""
        self._check_observation(observation)
        return self.preprocess({k: observation[k] for k in self.input_keys})

    def state(self, normalized: dict[str, Tensor], frame: int | None = None) -> Tensor:
        """Flat float state in `state_keys` order; `frame` picks one step of (B, T, D) inputs."""
        parts = [normalized[k] if frame is None else normalized[k][:, frame] for k in self.state_keys]
        return torch.cat([p.flatten(start_dim=1).float() for p in parts], dim=-1)

    def unnormalize(self, action: Tensor) -> Tensor:
        """Normalized action (B, A) -> raw env action with the base's own post-processor (on CPU)."""
        return self.postprocessor(action)

    def normalize_action(self, action: Tensor) -> Tensor:
        """Raw action (B, A) -> the base's normalized action space (the inverse of `unnormalize`)."""
        first_state = self.state_keys[0]
        placeholder = torch.zeros((action.shape[0], *self.config.input_features[first_state].shape))
        return self.preprocess({first_state: placeholder, ACTION: action})[ACTION]

    # ------------------------------------------------------------------ per-env chunk queues

    def reset(self, env_ids: Sequence[int] | Tensor | None = None) -> None:
        """Clear the chunk queues and observation histories of all sub-envs, or of `env_ids` only."""
        if env_ids is None or self._chunk_index is None:
            self._chunk = None
            self._chunk_index = None
            self._history = {}
            self._fresh = None
            self._provided = None
            return
        ids = torch.as_tensor(env_ids, dtype=torch.long).flatten().to(self._chunk_index.device)
        if ids.numel() and (ids.min() < 0 or ids.max() >= self._chunk_index.shape[0]):
            raise IndexError(f"env_ids {ids.tolist()} out of range for {self._chunk_index.shape[0]} sub-envs")
        self._chunk_index[ids] = self.n_action_steps
        self._fresh[ids] = True

    def queue_state(self) -> dict[str, Any]:
        """Every sub-env's chunk queue and observation history, to put back with `set_queue_state`: a loop
        that steps groups of envs apart keeps one state per group and swaps it in for the group's calls."""
        return {
            "chunk": self._chunk,
            "chunk_index": self._chunk_index,
            "history": self._history,
            "fresh": self._fresh,
            "chunk_started": self.chunk_started,
            "provided": self._provided,
        }

    def set_queue_state(self, state: dict[str, Any] | None) -> None:
        """Put back a `queue_state()`; None is the state after `reset()` (every queue empty)."""
        if state is None:
            self.reset()
            self.chunk_started = None
            return
        self._chunk, self._chunk_index = state["chunk"], state["chunk_index"]
        self._history, self._fresh = state["history"], state["fresh"]
        self.chunk_started, self._provided = state["chunk_started"], state["provided"]

    def _next_history(
        self, normalized: dict[str, Tensor], batch_size: int, device: torch.device
    ) -> tuple[Tensor, Tensor, Tensor, dict[str, Tensor]]:
        """(chunk, chunk_index, fresh, history) after this observation, without changing the queues (new
        tensors where they change; the chunk and its index are the queues' own unless they start over)."""
        chunk, chunk_index, fresh, previous = self._chunk, self._chunk_index, self._fresh, self._history
        if chunk is None or chunk.shape[0] != batch_size or chunk.device != device:
            chunk = torch.zeros(batch_size, self.n_action_steps, self.action_dim, device=device)
            chunk_index = torch.full((batch_size,), self.n_action_steps, dtype=torch.long, device=device)
            fresh = torch.ones(batch_size, dtype=torch.bool, device=device)
            previous = {}
        if not self.takes_history:
            history = {k: normalized[k] for k in self.input_keys}
            return chunk, chunk_index, torch.zeros_like(fresh), history
        history = {}
        for key in self.input_keys:
            current = normalized[key]
            before = previous.get(key)
            if self.n_obs_steps == 1:
                frames = current.unsqueeze(1)
            elif before is None:
                frames = current.unsqueeze(1).expand(-1, self.n_obs_steps, *current.shape[1:]).clone()
            else:
                frames = torch.cat([before[:, 1:], current.unsqueeze(1)], dim=1)
                # A sub-env that just reset starts its history with copies of its first observation (as
                # LeRobot's `populate_queues` does), not with the previous episode's frames.
                if bool(fresh.any()):
                    frames[fresh] = current[fresh].unsqueeze(1).expand_as(frames[fresh])
            history[key] = frames
        return chunk, chunk_index, torch.zeros_like(fresh), history

    def _update_history(self, normalized: dict[str, Tensor], batch_size: int, device: torch.device) -> None:
        self._chunk, self._chunk_index, self._fresh, self._history = self._next_history(
            normalized, batch_size, device
        )

    def chunk_request(self, normalized: dict[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]] | None:
        """The base query the next `actions(normalized)` call would make: (rows, their base inputs), or
        None when no sub-env needs a new chunk; the queues are not touched. Compute the chunk with
        `predict_chunk(inputs)` (in another thread if you like) and hand it over with `provide_chunk`."""
        batch_size = normalized[self.state_keys[0]].shape[0]
        device = normalized[self.state_keys[0]].device
        _, chunk_index, _, history = self._next_history(normalized, batch_size, device)
        need = chunk_index >= self.n_action_steps
        if not bool(need.any()):
            return None
        rows = need.nonzero().flatten()
        return rows, {k: v[rows] for k, v in history.items()}

    def provide_chunk(self, rows: Tensor, chunk: Tensor) -> None:
        """A chunk for `rows` (from `chunk_request`) that the next `actions` call uses instead of running
        the base; that call fails if its rows differ."""
        self._provided = (rows, chunk)

    def predict_chunk(
        self, inputs: dict[str, Tensor], noise: Tensor | None = None, sampler: nn.Module | None = None
    ) -> Tensor:
        """Normalized base chunk (b, n_action_steps, A) for base inputs (histories for a history base), with
        the configured sampler and starting noise; touches no queue. `sampler` is a `thread_sampler()`, for
        calls from several threads at once."""
        return self._predict_chunk(inputs, noise, sampler)

    def thread_sampler(self) -> nn.Module:
        """The base policy with a sampler state of its own on the same (shared) weights, for one thread
        that predicts chunks beside others (`predict_chunk(..., sampler=)`): diffusers' schedulers keep
        their timesteps (and DPM-Solver++ its previous model outputs) on the scheduler object, so two
        concurrent samplings on one would mix their steps. Other base types keep no such state."""
        policy = self.policy
        diffusion = getattr(policy, "diffusion", None)
        scheduler = getattr(diffusion, "noise_scheduler", None)
        if scheduler is None:
            return policy
        # Shallow copies: the new module dicts hold the very same sub-modules (the U-Net's parameters are
        # not copied); only the scheduler, a plain attribute, is the copy's own.
        own_diffusion = copy.copy(diffusion)
        own_diffusion.noise_scheduler = copy.deepcopy(scheduler)
        own_policy = copy.copy(policy)
        own_policy._modules = {**policy._modules, "diffusion": own_diffusion}
        return own_policy

    def _predict_chunk(
        self, inputs: dict[str, Tensor], noise: Tensor | None, sampler: nn.Module | None = None
    ) -> Tensor:
        """Normalized base action chunk (b, n_action_steps, A) for the base's (history) inputs."""
        if noise is None and self.fixed_noise is not None:
            rows = next(iter(inputs.values())).shape[0]
            noise = self.fixed_noise.to(self.device).unsqueeze(0).expand(rows, -1, -1)
        kwargs = {"noise": noise} if noise is not None else {}
        chunk = (sampler or self.policy).predict_action_chunk(dict(inputs), **kwargs)
        if chunk.ndim != 3 or chunk.shape[1] < self.n_action_steps:
            raise RuntimeError(
                f"the base policy returned a chunk of shape {tuple(chunk.shape)}, expected "
                f"(B, >= {self.n_action_steps}, {self.action_dim})"
            )
        return chunk[:, : self.n_action_steps].float()

    def actions(self, normalized: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """Normalized inputs (`normalize`'s) -> normalized base action (B, A) from the per-env chunk queues.

        Sub-envs whose queue is empty get a fresh chunk, in one batched base call over those sub-envs only.
        """
        batch_size = normalized[self.state_keys[0]].shape[0]
        device = normalized[self.state_keys[0]].device
        self._update_history(normalized, batch_size, device)
        need = self._chunk_index >= self.n_action_steps
        self.chunk_started = need.clone()
        provided, self._provided = self._provided, None
        if bool(need.any()):
            rows = need.nonzero().flatten()
            if provided is not None:
                if not torch.equal(provided[0].to(rows.device), rows):
                    raise RuntimeError(
                        f"provide_chunk gave rows {provided[0].tolist()}, but sub-envs {rows.tolist()} "
                        "need a chunk"
                    )
                chunk = provided[1].to(self._chunk.device)
            else:
                inputs = {k: v[rows] for k, v in self._history.items()}
                chunk = self._predict_chunk(inputs, noise[rows] if noise is not None else None)
            self._chunk[rows] = chunk
            self._chunk_index[rows] = 0
        elif provided is not None:
            raise RuntimeError(
                f"provide_chunk gave rows {provided[0].tolist()}, but no sub-env needs a chunk"
            )
        actions = self._chunk[torch.arange(batch_size, device=device), self._chunk_index]
        self._chunk_index += 1
        return actions

    def chunk(self, normalized: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """Normalized inputs -> a fresh normalized chunk (B, n_action_steps, A); the queues are not touched.

        A base that takes an observation history sees the current observation repeated.
        """
        inputs = {k: normalized[k] for k in self.input_keys}
        if self.takes_history:
            inputs = {k: v.unsqueeze(1).expand(-1, self.n_obs_steps, *v.shape[1:]) for k, v in inputs.items()}
        return self._predict_chunk(inputs, noise)
