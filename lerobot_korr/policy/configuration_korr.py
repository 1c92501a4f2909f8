"""Configuration of the `korr` policy: a Koopman-guided residual around a frozen LeRobot chunking policy.

Defaults follow the paper's Table 7 (the online fine-tuning hyper-parameters it shares with ResiP).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamConfig

DYNAMICS_CHOICES = ("koopman", "none", "mlp")
KOOPMAN_OPERATOR_CHOICES = ("free", "stable")
ACTIVATION_CHOICES = ("relu", "tanh", "gelu", "elu")
BASE_NOISE_SCHEDULER_CHOICES = ("DDPM", "DDIM", "DPMSolver++")
# Samplers whose step adds no noise: with a fixed starting noise the base is deterministic.
BASE_DETERMINISTIC_SCHEDULERS = ("DDIM", "DPMSolver++")
BASE_INITIAL_NOISE_CHOICES = ("random", "fixed", "zero")
BASE_RUNTIME_CHOICES = ("eager", "torchscript")  # policy/base_runtime.py
EXPLORATION_NOISE_CHOICES = ("step", "chunk")
CRITIC_INPUT_CHOICES = ("state", "state_base_action")
RESIDUAL_SQUASH_CHOICES = ("none", "tanh")


@PreTrainedConfig.register_subclass("korr")
@dataclass
class KORRConfig(PreTrainedConfig):
    """Configuration for `KORRPolicy`.

    Base policy:
        base_policy_path: Hub repo id or local directory of a LeRobot chunking-policy checkpoint
            (`config.json`, `model.safetensors`, `policy_preprocessor.json`, `policy_postprocessor.json`).
            A save writes a local directory relative to its own folder, and a relative directory in a saved
            config is resolved against that folder; elsewhere it is relative to the working directory.
        base_policy_revision: Hub revision of the base. Resolved to a commit hash when the base is loaded,
            so a saved `korr` checkpoint always pins the exact base it was refined on. Ignored for local dirs.
        base_num_inference_steps: overrides the base's diffusion `num_inference_steps` (speed knob);
            `None` keeps the base's own value.
        base_noise_scheduler: "DDPM", "DDIM" or "DPMSolver++" replaces the diffusion base's sampler on the
            same weights; `None` keeps the base's own. DDIM's step is deterministic (eta = 0); "DPMSolver++"
            is diffusers' 2nd-order multistep DPM-Solver++ on the base's own beta schedule, prediction type
            and x0 clipping, also deterministic, and nearer DDIM-100's chunk at few steps (docs/speed.md).
        base_initial_noise: "random" draws each chunk's starting noise afresh, as LeRobot does; "fixed"
            starts every chunk of every sub-env from one noise tensor drawn with `base_noise_seed`, so
            with DDIM the base is a deterministic function of its inputs (the same chunk for the same
            observation history); "zero" starts every chunk from zeros (the distribution's centre).
            DDPM adds fresh noise at every denoising step, so "fixed" and "zero" need DDIM or DPMSolver++.
            Refinement and evaluation read these from the save, so a refined policy runs its base as
            it was trained.
        base_runtime: "eager" runs the diffusion base's U-Net as PyTorch modules; "torchscript" as a
            frozen TorchScript graph of the same weights, traced at the first chunk: 1.2x faster a pass on
            a CPU, outputs within 1e-4 of eager, but no gain measured in the whole rollout loop
            (docs/speed.md). Rounding differs from eager's, so
            contact-rich episodes diverge as they do across batch sizes; the save records it.

    Dynamics (what the residual actor conditions on):
        dynamics: "koopman" (KORR: z' = A g(x) + B a_base), "none" (ResiP: the actor sees [x, a_base]),
            "mlp" (ResiP + non-linear dynamics: a 2-layer MLP predicts x', the actor sees it).
        obs_lift_dim: dimension of the Koopman observable space g(x).
        lift_hidden_dims: hidden widths of the lift MLP g.
        koopman_operator: "stable" (A = W * min(1, rho / ||W||_2), so the spectral radius of A is at most
            `koopman_max_spectral_norm`) or "free" (an unconstrained matrix A, as in the official code).
            "stable" is the default because of what the two did on one_leg (docs/results.md): on
            held-out rollouts the free A's one-step error was 22.5 times its targets' variance after
            1M env steps (chained predictions grew ~255x a step), the stable A's 0.07 after 168k; and
            the free A's input scale stopped most of its early PPO updates after 2 of 50 epochs.
        koopman_init_std: std of the N(0, std^2) initialization of A (or W) and B. The official code uses 1.
        mlp_dynamics_hidden_dim: hidden width of the "mlp" dynamics model.
        detach_dynamics_from_rl: True is the paper's "w/o bkp" ablation: RL gradients do not reach the
            dynamics (the actor input is detached).
        goal_conditioned: append a goal (set with `KORRPolicy.set_goal`) to the actor input.
        state_clip: the residual, critic and dynamics see the state normalized with the base's stats and
            clipped to [-state_clip, state_clip]. Features that are nearly constant in the base's data
            (a fixed fixture's quaternion, say) have tiny stats and would otherwise blow up to hundreds.

    Residual actor and critic (Table 7):
        action_scale: executed action = base + action_scale * residual, in the base's normalized action space.
        init_log_std / learn_std: log std of the Gaussian residual (fixed at -1 by default).
        init_log_std_per_dim: one log std per action dimension instead of `init_log_std` (empty: all equal).
        residual_action_dims: the action dimensions the residual acts on (mean and noise; the others stay
            the base's and add nothing to log-probabilities); empty means all of them.
        residual_squash: "none" (the actor's mean is the residual: PPO's Gaussian around an unbounded mean)
            or "tanh" (the mean is tanh(mu), so the executed action is a_base + action_scale * tanh(mu), at
            most `action_scale` from the base on every dimension): the off-policy learner's actor
            (`lerobot-korr-train --algorithm=td3`, as ResFiT's). Everything that acts (training rollouts,
            evaluation, `select_action`, `predict_action_chunk`) goes through the same mean, and a save
            records the field, so a refined policy acts the same way whichever algorithm trained it.
        exploration_noise: "step" samples the residual's Gaussian noise afresh at every step; "chunk" holds
            one draw per sub-env for the base chunk it was drawn in, fresh when the base starts a new chunk.
            The arm's servos track per-step jitter at ~0.7 of its size and a target held over a chunk at
            ~0.95 (docs/refinement.md, "Closing the gaps to ResiP"): held noise moves the arm the way it is
            drawn.
            The log-probability stays the per-step Gaussian's, as in gSDE's PPO.
        critic_input: "state" (V(x)) or "state_base_action" (V(x, a_base), as ResiP's critic): every freshly
            sampled base chunk changes the return, and a critic that sees a_base can predict that part.
        actor_*/critic_*: MLP sizes; the actor's last layer has no bias and is initialized to zero
            (`actor_last_layer_std=0`), so at initialization the executed action equals the base action.
        deterministic_eval: `select_action` uses the residual mean instead of a sample.
        embed_base: save a copy of the base checkpoint with the residual (default: a pinned reference only).

    Offline warm start (`lerobot-train --policy.type=korr`) trains the dynamics only on
    (x_t, a_t, x_{t+1}) demonstration transitions with Adam (`optimizer_lr`).
    """

    # The base policy to refine.
    base_policy_path: str | None = None
    base_policy_revision: str | None = None
    base_num_inference_steps: int | None = None
    base_noise_scheduler: str | None = None
    base_initial_noise: str = "random"
    base_noise_seed: int = 0
    base_runtime: str = "eager"

    # Dynamics.
    dynamics: str = "koopman"
    obs_lift_dim: int = 256
    lift_hidden_dims: tuple[int, ...] = (256,)
    koopman_operator: str = "stable"
    koopman_init_std: float = 1.0
    koopman_max_spectral_norm: float = 1.0
    mlp_dynamics_hidden_dim: int = 256
    detach_dynamics_from_rl: bool = False
    goal_conditioned: bool = False
    state_clip: float = 10.0

    # Residual actor.
    action_scale: float = 0.1
    init_log_std: float = -1.0
    init_log_std_per_dim: tuple[float, ...] = ()
    residual_action_dims: tuple[int, ...] = ()
    exploration_noise: str = "step"
    residual_squash: str = "none"
    learn_std: bool = False
    actor_hidden_size: int = 256
    actor_num_layers: int = 2
    actor_activation: str = "relu"
    actor_last_layer_std: float = 0.0
    actor_bias_on_last_layer: bool = False

    # Critic.
    critic_hidden_size: int = 256
    critic_num_layers: int = 2
    critic_activation: str = "relu"
    critic_last_layer_std: float = 0.25
    critic_last_layer_bias_const: float = 0.25
    critic_input: str = "state"

    deterministic_eval: bool = True
    # Also store a copy of the base checkpoint (under `base/`) with every save, and load from that copy:
    # a self-contained policy, e.g. when the base is a local directory others cannot reach. Off by default,
    # so a refined policy is only the residual, the dynamics and a pinned reference to its base.
    embed_base: bool = False

    # Empty on purpose: the korr pipelines' (un)normalizer steps are identities, because normalization is
    # the base's own (applied inside the policy). The steps exist so that LeRobot's CLIs, which override
    # `normalizer_processor` when training from a saved checkpoint, can load korr checkpoints too.
    normalization_mapping: dict[str, NormalizationMode] = field(default_factory=dict)

    # Offline dynamics warm start through stock `lerobot-train`.
    optimizer_lr: float = 1e-3
    optimizer_weight_decay: float = 0.0
    # The last frame of an episode has no successor state to predict.
    drop_n_last_frames: int = 1

    # A refined policy is pushed explicitly (see `KORRPolicy.push_to_hub`), not at the end of every
    # `lerobot-train` run.
    push_to_hub: bool = False  # type: ignore[assignment]

    def __post_init__(self) -> None:
        super().__post_init__()
        problems: list[str] = []
        if self.dynamics not in DYNAMICS_CHOICES:
            problems.append(f"dynamics must be one of {DYNAMICS_CHOICES}, got {self.dynamics!r}")
        if self.koopman_operator not in KOOPMAN_OPERATOR_CHOICES:
            problems.append(
                f"koopman_operator must be one of {KOOPMAN_OPERATOR_CHOICES}, got {self.koopman_operator!r}"
            )
        choices = {
            "base_noise_scheduler": (None, *BASE_NOISE_SCHEDULER_CHOICES),
            "base_initial_noise": BASE_INITIAL_NOISE_CHOICES,
            "base_runtime": BASE_RUNTIME_CHOICES,
            "exploration_noise": EXPLORATION_NOISE_CHOICES,
            "critic_input": CRITIC_INPUT_CHOICES,
            "residual_squash": RESIDUAL_SQUASH_CHOICES,
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                problems.append(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        if (
            self.base_initial_noise != "random"
            and self.base_noise_scheduler not in BASE_DETERMINISTIC_SCHEDULERS
        ):
            problems.append(
                f"base_initial_noise={self.base_initial_noise!r} needs base_noise_scheduler='DDIM' or "
                f"'DPMSolver++' (got {self.base_noise_scheduler!r}): DDPM adds fresh noise at every "
                "denoising step, so a fixed starting noise does not make the base deterministic"
            )
        self.init_log_std_per_dim = tuple(float(v) for v in self.init_log_std_per_dim)
        if any(v != v or abs(v) == float("inf") for v in self.init_log_std_per_dim):
            problems.append(f"init_log_std_per_dim must be finite, got {self.init_log_std_per_dim!r}")
        self.residual_action_dims = tuple(self.residual_action_dims)
        if any(not isinstance(d, int) or isinstance(d, bool) or d < 0 for d in self.residual_action_dims):
            problems.append(
                f"residual_action_dims must be non-negative integers, got {self.residual_action_dims!r}"
            )
        elif len(set(self.residual_action_dims)) != len(self.residual_action_dims):
            problems.append(f"residual_action_dims has repeated dimensions: {self.residual_action_dims!r}")
        for name in ("actor_activation", "critic_activation"):
            if getattr(self, name) not in ACTIVATION_CHOICES:
                problems.append(f"{name} must be one of {ACTIVATION_CHOICES}, got {getattr(self, name)!r}")
        positive_ints = (
            "obs_lift_dim",
            "mlp_dynamics_hidden_dim",
            "actor_hidden_size",
            "actor_num_layers",
            "critic_hidden_size",
            "critic_num_layers",
        )
        for name in positive_ints:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
                problems.append(f"{name} must be a positive integer, got {value!r}")
        self.lift_hidden_dims = tuple(self.lift_hidden_dims)
        if any((not isinstance(d, int)) or d <= 0 for d in self.lift_hidden_dims):
            problems.append(f"lift_hidden_dims must be positive integers, got {self.lift_hidden_dims!r}")
        positive_floats = (
            "action_scale",
            "koopman_init_std",
            "koopman_max_spectral_norm",
            "optimizer_lr",
            "state_clip",
        )
        for name in positive_floats:
            value = getattr(self, name)
            if not (isinstance(value, int | float) and value > 0 and value != float("inf")):
                problems.append(f"{name} must be a finite positive number, got {value!r}")
        for name in ("actor_last_layer_std", "critic_last_layer_std", "optimizer_weight_decay"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and 0 <= value < float("inf")):
                problems.append(f"{name} must be a finite non-negative number, got {value!r}")
        if self.init_log_std != self.init_log_std or abs(self.init_log_std) == float("inf"):
            problems.append(f"init_log_std must be finite, got {self.init_log_std!r}")
        if self.base_num_inference_steps is not None and self.base_num_inference_steps <= 0:
            problems.append(
                "base_num_inference_steps must be a positive integer or None, "
                f"got {self.base_num_inference_steps}"
            )
        if self.drop_n_last_frames < 1:
            problems.append(
                "drop_n_last_frames must be >= 1 (the last frame has no next state), "
                f"got {self.drop_n_last_frames}"
            )
        if self.base_policy_path is not None and not str(self.base_policy_path).strip():
            problems.append("base_policy_path must not be empty")
        if problems:
            raise ValueError("Invalid KORRConfig: " + "; ".join(problems))

    # Offline training samples (x_t, a_t, x_{t+1}): the current and the next observation, the current action.
    @property
    def observation_delta_indices(self) -> list[int]:
        return [0, 1]

    @property
    def action_delta_indices(self) -> list[int]:
        return [0]

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamConfig:
        return AdamConfig(lr=self.optimizer_lr, weight_decay=self.optimizer_weight_decay)

    def get_scheduler_preset(self) -> None:
        return None

    def _save_pretrained(self, save_directory: Path) -> None:
        # A korr policy's features are its base's. Not persisting them lets LeRobot's `make_policy` fill them
        # from the env or dataset at hand, so a mismatch with the base is reported when the policy is built.
        saved = copy.copy(self)
        saved.input_features = {}
        saved.output_features = {}
        PreTrainedConfig._save_pretrained(saved, save_directory)

    def validate_features(self) -> None:
        # The features are checked against the base policy's once it is loaded (see `KORRPolicy`).
        return None
