"""Configuration of `lerobot-korr-train`, parsed with draccus like `lerobot-train`'s `TrainPipelineConfig`.

`algorithm` picks the learner: "ppo" (the default) or "td3". Every PPO hyper-parameter is a field of
`PPOConfig`; the defaults are ResiP's published settings (Ankile et al. 2024), which the KORR paper keeps
(its Table 7 lists the residual/critic network settings, which live on the policy's `KORRConfig`). Every
TD3 hyper-parameter is a field of `TD3Config`, with ResFiT's residual-TD3 defaults (Ankile et al. 2025)
except where a 2-core measurement sized them (each such field says so).
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import draccus
from lerobot import envs
from lerobot.configs.default import WandBConfig
from lerobot.configs.policies import PreTrainedConfig

from lerobot_korr.policy.configuration_korr import CRITIC_INPUT_CHOICES
from lerobot_korr.rl.checkpoint import RUN_LOCK_NAME

logger = logging.getLogger(__name__)

TRAIN_CONFIG_NAME = "train_config.json"
# The learners `--algorithm` names; `lerobot_korr.rl.algorithms.ALGORITHMS` maps each to its class.
ALGORITHM_CHOICES = ("ppo", "td3")

# Fields a resumed run may change: where and how the run executes, and how far it goes. Every other field
# (the env, the policy, PPO's hyper-parameters, seeds, evaluation) defines the experiment, so a run directory
# continues only with the config that made it. Dotted prefixes match whole sub-configs.
RESUMABLE_FIELDS = (
    "resume",
    "output_dir",
    "job_name",
    "num_iterations",
    "save_freq",
    "keep_last_n_checkpoints",
    "torch_num_threads",
    "num_workers",
    # The overlapped loop fills the same buffers as the sequential one (tests/test_base_speed.py).
    "overlap",
    "distributed_timeout_s",
    "wandb",
    # How often to evaluate goes with how far the run goes (the quickstart spaces its evaluations over the
    # budget); the evaluation itself (seeds, episodes, disturbance) is part of the experiment.
    "eval.freq",
    "eval.num_envs",
    "td3.demo_relabel_cache",
    "td3.checkpoint_replay",
    "policy.device",
    "policy.base_runtime",
    "policy.use_amp",
    "policy.push_to_hub",
    "policy.repo_id",
    "policy.private",
    "policy.tags",
    "policy.license",
    # Filled in from the base when the policy is built; a base that no longer fits is refused by name there.
    "policy.input_features",
    "policy.output_features",
)


@dataclass
class PPOConfig:
    """PPO (appendix G of the paper) with ResiP's defaults."""

    # Discount factor. Close to 1 because the reward is sparse and episodes are hundreds of steps long.
    gamma: float = 0.999
    # GAE lambda: the bias/variance trade-off of the advantage estimate.
    gae_lambda: float = 0.95
    # PPO clipping range epsilon of the probability ratio.
    clip_coef: float = 0.2
    # Also clip the value update around the rollout-time value (CleanRL's `clip_vloss`); ResiP leaves it off.
    clip_vloss: bool = False
    # Weight c1 of the value loss E[(V(x_t) - V_hat_t)^2].
    vf_coef: float = 1.0
    # Weight c2 of the entropy bonus. 0 because the residual's std is fixed (`learn_std=false`).
    ent_coef: float = 0.0
    # Weight of the Koopman (or MLP) dynamics prediction loss, added to the PPO loss on the same minibatch.
    dynamics_coef: float = 1.0
    # Normalize advantages to zero mean and unit std within each minibatch.
    norm_adv: bool = True
    # Scale rewards by a running std of the discounted return (gymnasium's NormalizeReward).
    normalize_reward: bool = False
    # Clip on normalized rewards when `normalize_reward` is on.
    reward_clip: float = 10.0
    # Gradient-norm clipping, applied to the actor (with dynamics) and the critic parameters separately.
    max_grad_norm: float = 1.0
    # Stop an iteration's update epochs early once the approximate KL to the rollout policy exceeds this.
    # `None` disables early stopping.
    target_kl: float | None = 0.1
    # Passes over the rollout buffer per iteration.
    update_epochs: int = 50
    # Minibatches per epoch; the minibatch size is num_envs * steps_per_iteration / num_minibatches.
    num_minibatches: int = 1
    # AdamW learning rates: the actor group also holds the dynamics model.
    lr_actor: float = 3e-4
    lr_critic: float = 5e-3
    # AdamW weight decay for both groups.
    weight_decay: float = 1e-6
    # Linear learning-rate warm-up length, in iterations, then the `lr_schedule`.
    warmup_iterations_actor: int = 10
    warmup_iterations_critic: int = 10
    # After the warm-up: "cosine" decays to `min_lr_ratio * lr` over `lr_horizon_iterations` (and stays
    # there after), "constant" holds the peak.
    lr_schedule: str = "cosine"
    # The cosine's length in iterations, warm-up included; `None` uses the run's `num_iterations`. A
    # horizon of its own keeps the lr of a short run (or a run extended on resume) where it was meant to
    # be: over the experiment's 90 iterations the cosine to 0 left the actor a mean lr of half its peak.
    # ResiP's schedule spans its whole ~1,400-iteration horizon.
    lr_horizon_iterations: int | None = None
    min_lr_ratio: float = 0.0
    # End an episode cut at its cap as done (no bootstrap from its last observation's value), as ResiP
    # (`truncation_as_done: true`). The observation carries no time, so V(x) at the cap cannot tell that
    # the episode ends there; a bootstrap credits the cap with a value the critic cannot predict.
    truncation_as_done: bool = False
    # Train only the critic for this many first iterations (the actor's lr is 0), so that early advantages
    # come from a value function that has seen the base policy's returns.
    critic_only_iterations: int = 0

    def __post_init__(self) -> None:
        problems: list[str] = []
        for name in ("gamma", "gae_lambda"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                problems.append(f"ppo.{name} must be in [0, 1], got {getattr(self, name)}")
        for name in ("clip_coef", "lr_actor", "lr_critic", "max_grad_norm", "reward_clip"):
            if not getattr(self, name) > 0:
                problems.append(f"ppo.{name} must be > 0, got {getattr(self, name)}")
        for name in ("vf_coef", "ent_coef", "dynamics_coef", "weight_decay", "min_lr_ratio"):
            if getattr(self, name) < 0:
                problems.append(f"ppo.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("update_epochs", "num_minibatches"):
            if getattr(self, name) < 1:
                problems.append(f"ppo.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("warmup_iterations_actor", "warmup_iterations_critic", "critic_only_iterations"):
            if getattr(self, name) < 0:
                problems.append(f"ppo.{name} must be >= 0, got {getattr(self, name)}")
        if self.lr_schedule not in ("cosine", "constant"):
            problems.append(f"ppo.lr_schedule must be 'cosine' or 'constant', got {self.lr_schedule!r}")
        if self.lr_horizon_iterations is not None and self.lr_horizon_iterations < 1:
            problems.append(
                f"ppo.lr_horizon_iterations must be >= 1 or null, got {self.lr_horizon_iterations}"
            )
        if self.target_kl is not None and self.target_kl <= 0:
            problems.append(f"ppo.target_kl must be > 0 or null, got {self.target_kl}")
        if problems:
            raise ValueError("Invalid PPO config: " + "; ".join(problems))


@dataclass
class TD3Config:
    """The off-policy learner (`--algorithm=td3`): TD3 on the same `korr` residual, with demos in its replay.

    The actor is the policy's residual with `policy.residual_squash=tanh`: it reads the policy's actor input
    (z' = A g(x) + B a_base for koopman, [x, a_base] for none) and executes a_base + action_scale * tanh(mu).
    The critics Q_k(x, a_base, a_exe), their targets, the target actor, the optimizers and the replay are
    this learner's training state (in the checkpoint's training_state), not part of the policy's save.

    Defaults are ResFiT's residual TD3 (`resfit/rl_finetuning/config/residual_td3.py` and `rlpd.py`)
    unless a field says a 2-core measurement (`results/bench_td3_2core.txt`) sized it.
    """

    # Discount factor (ResFiT 0.99; with n-step 3 a reward reaches back ~100 steps at full weight).
    gamma: float = 0.99
    # n-step TD targets: the discounted sum of up to `n_step` rewards, then gamma^n * min Q_target at the
    # state after them; the sum stops at an episode's end (terminated: no bootstrap; truncated or cut:
    # bootstrap from its last observation). 1 is plain TD3.
    n_step: int = 3
    # Transitions per gradient update, online and demo rows together.
    batch_size: int = 256
    # Online transitions kept (the oldest are overwritten first), split evenly over the envs' columns.
    replay_capacity: int = 200_000
    # Demonstration datasets for the replay: LeRobot datasets as `lerobot-korr-collect` writes them, each
    # a local dataset root or a Hub repo id. Each frame is relabelled with the base's own action there
    # (see `lerobot_korr.rl.demos`).
    demo_datasets: list[str] = field(default_factory=list)
    # Use at most this many (first) episodes of each demo dataset; `None` takes all.
    demo_episodes: int | None = None
    # A folder where the demos' relabelled base actions are kept, keyed by everything they depend on (the
    # base's weights and sampler, the frames, the seed): a later run on the same base and demos reads them
    # instead of running the base over every frame again (tens of minutes for 300 episodes on 2 cores).
    # `None` relabels in every run. Where it is does not change a run, so a resume may name another.
    demo_relabel_cache: str | None = None
    # Share of every update batch drawn from the online replay, the rest from the demos (LeRobot's
    # `OnlineOfflineMixer.online_ratio`; ResFiT's offline_fraction 0.5). Without demos every row is online.
    online_ratio: float = 0.5
    # Critic updates per env transition collected (the update-to-data ratio), interleaved with the steps:
    # after each vector-env step, `utd_ratio * num_envs` updates (the fraction carried over). ResFiT: 4
    # with its single env. Sized for 2 cores (`results/bench_td3_2core.txt`): an update of the default
    # policy costs about 6x a transition's rollout, so 0.25 keeps the updates near the rollout's cost;
    # with 16 envs that is 4 critic updates (and 1 actor update) per vector-env step, ResFiT's cadence.
    utd_ratio: float = 0.25
    # One actor update (and soft target update of the actor) every this many critic updates (ResFiT: 1
    # actor update per 4 critic updates).
    actor_update_interval: int = 4
    # Env transitions collected (the base plus `warmup_noise`) before the first update (ResFiT 10,000).
    learning_starts: int = 10_000
    # Before `learning_starts`: the executed action is the base's plus uniform noise in
    # [-warmup_noise, warmup_noise] on each acted dimension, in the base's normalized action space
    # (ResFiT's random_action_noise_scale 0.2 around the base policy). 0 collects the base alone.
    warmup_noise: float = 0.2
    # Critic-only updates before the actor's first update (ResFiT's critic warm-up, 10,000 updates).
    # Here they are interleaved with collection at the UTD ratio rather than run in one block.
    critic_warmup_updates: int = 10_000
    # Gaussian exploration noise added to the executed action (normalized action units) after
    # `learning_starts`: its std goes linearly from `exploration_std_start` to `exploration_std_end` over
    # the first `exploration_std_steps` env transitions, then stays (ResFiT: 0.05 to 0.05 over 300k).
    # `policy.exploration_noise` says whether a draw is fresh per step or held over the base's chunk.
    exploration_std_start: float = 0.05
    exploration_std_end: float = 0.05
    exploration_std_steps: int = 300_000
    # Target policy smoothing: the target action gets noise of the current exploration std, clipped to
    # +-`target_noise_clip` (ResFiT: on, clip 0.3).
    target_policy_noise: bool = True
    target_noise_clip: float = 0.3
    # Soft (Polyak) update rate of the target critics and the target actor (ResFiT 0.005).
    tau: float = 0.005
    # The Q ensemble: `num_critics` heads; a TD target is the minimum over `target_min_critics` heads
    # drawn at random per update (REDQ); the actor ascends the mean over all heads. ResFiT: 10 and 2.
    # Sized for 2 cores: 10 heads cost 1.7-3.5x 2 (`results/bench_td3_2core.txt`), and an ensemble pays
    # off at UTD ratios 2 cores cannot afford; 2 and 2 is TD3's clipped double Q.
    num_critics: int = 2
    target_min_critics: int = 2
    # What each head reads besides the executed action: "state_base_action" ([x, a_base, a_exe]: the base's
    # action told apart from the residual's, as the actor reads it) or "state" ([x, a_exe]: ResFiT's critic,
    # whose q_agent passes the observation and the combined action only). The policy's own critic_input
    # names the same choices for PPO's V.
    critic_input: str = "state_base_action"
    # Each head: an MLP on its input with `critic_num_layers` hidden layers of this width, each
    # followed by LayerNorm (with `critic_layer_norm`) and ReLU. ResFiT: 1024 wide, 2 layers, LayerNorm;
    # 1024 x 10 heads costs 6x 256 x 10 an update on 2 cores (`results/bench_td3_2core.txt`).
    critic_hidden_size: int = 256
    critic_num_layers: int = 2
    critic_layer_norm: bool = True
    # AdamW learning rates of the actor (the residual MLP), the critics and the dynamics model, and their
    # weight decay (ResFiT: actor 1e-6, critic 1e-4, torch's AdamW default decay 0.01). The dynamics has
    # its own rate (PPO's actor rate): ResFiT has no dynamics model, and at the actor's 1e-6 it would not
    # learn. Under `policy.detach_dynamics_from_rl=false` the actor's loss reaches it too.
    lr_actor: float = 1e-6
    lr_critic: float = 1e-4
    lr_dynamics: float = 3e-4
    weight_decay: float = 0.01
    # Gradient-norm clipping of the critics, the actor and the dynamics, each on its own (ResFiT 1.0).
    max_grad_norm: float = 1.0
    # Weight of the Koopman (or MLP) dynamics loss on the replay minibatches, every update.
    dynamics_coef: float = 1.0
    # Weight w of an L2 penalty on the residual in the actor's loss, -Q + w * mean(r^2) with r the
    # executed residual (action_scale * tanh(mu)) in normalized action units: it keeps the actor near the
    # base where the critic has seen few actions. A Q slope g along r is balanced at r = g / (2 w). ResFiT's
    # action_l2_reg_weight; 0 (its default) leaves the loss plain TD3's.
    residual_l2_weight: float = 0.0
    # Weight b of a behaviour-cloning term on the batch's demo rows (TD3+BC, Fujimoto & Gu 2021), the
    # actor's loss -Q + b * mean over demo rows of |a - a_demo|^2, a the refined action at the demo's (x,
    # a_base): it pulls the residual toward the expert where the demos show it. Without it the critic sees
    # one action per demo state and cannot tell the expert's from another (measured: TD3's residual at
    # 269k env steps moved away from the demos' actions, results/residual_bc/resip_td3_it24_score.json).
    # 0 (ResFiT's choice) leaves the loss plain TD3's; it needs `demo_datasets`.
    bc_weight: float = 0.0
    # End an episode cut at its cap as terminal (no bootstrap). Off (ResFiT): the target bootstraps from
    # the episode's last observation, with the base's action there taken as the first of a fresh chunk.
    truncation_as_done: bool = False
    # Whether a checkpoint keeps the online replay and the relabelled demos (True: a resume continues
    # exactly as the uninterrupted run). False keeps the networks, optimizers and counters only: a few MB
    # where the replay of 200k transitions takes over a hundred, small enough to commit or copy between
    # machines. A run resumed from such a checkpoint relabels its demos again from `demo_datasets` (quick
    # with `demo_relabel_cache`) and refills the online replay with the current policy and exploration,
    # updating again once it holds `learning_starts` transitions: another run than the uninterrupted one,
    # by the replay it learns from. It changes what is saved, not the run, so a resume may switch it.
    checkpoint_replay: bool = True

    def __post_init__(self) -> None:
        problems: list[str] = []
        if not 0.0 <= self.gamma <= 1.0:
            problems.append(f"td3.gamma must be in [0, 1], got {self.gamma}")
        if not 0.0 <= self.online_ratio <= 1.0:
            problems.append(f"td3.online_ratio must be in [0, 1], got {self.online_ratio}")
        if not 0.0 < self.tau <= 1.0:
            problems.append(f"td3.tau must be in (0, 1], got {self.tau}")
        for name in (
            "n_step",
            "batch_size",
            "replay_capacity",
            "actor_update_interval",
            "num_critics",
            "target_min_critics",
            "critic_hidden_size",
            "critic_num_layers",
        ):
            if getattr(self, name) < 1:
                problems.append(f"td3.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("learning_starts", "critic_warmup_updates", "exploration_std_steps"):
            if getattr(self, name) < 0:
                problems.append(f"td3.{name} must be >= 0, got {getattr(self, name)}")
        for name in ("lr_actor", "lr_critic", "lr_dynamics", "max_grad_norm", "utd_ratio"):
            if not getattr(self, name) > 0:
                problems.append(f"td3.{name} must be > 0, got {getattr(self, name)}")
        for name in (
            "weight_decay",
            "dynamics_coef",
            "warmup_noise",
            "exploration_std_start",
            "exploration_std_end",
            "target_noise_clip",
            "residual_l2_weight",
            "bc_weight",
        ):
            if getattr(self, name) < 0:
                problems.append(f"td3.{name} must be >= 0, got {getattr(self, name)}")
        if self.target_min_critics > self.num_critics:
            problems.append(
                f"td3.target_min_critics ({self.target_min_critics}) must be <= td3.num_critics "
                f"({self.num_critics})"
            )
        if self.critic_input not in CRITIC_INPUT_CHOICES:
            problems.append(
                f"td3.critic_input must be one of {CRITIC_INPUT_CHOICES}, got {self.critic_input!r}"
            )
        if self.demo_episodes is not None and self.demo_episodes < 1:
            problems.append(f"td3.demo_episodes must be >= 1 or null, got {self.demo_episodes}")
        self.demo_datasets = [str(d) for d in self.demo_datasets]
        if any(not d.strip() for d in self.demo_datasets):
            problems.append(f"td3.demo_datasets must not hold empty names, got {self.demo_datasets!r}")
        if self.bc_weight > 0 and (not self.demo_datasets or self.online_ratio >= 1.0):
            problems.append(
                f"td3.bc_weight={self.bc_weight} clones the demos' actions: it needs td3.demo_datasets and "
                f"td3.online_ratio < 1 (got {len(self.demo_datasets)} datasets, ratio {self.online_ratio})"
            )
        if problems:
            raise ValueError("Invalid TD3 config: " + "; ".join(problems))

    def exploration_std(self, env_steps: int) -> float:
        """The exploration noise's std after `env_steps` env transitions (linear, then constant)."""
        if self.exploration_std_steps == 0:
            return self.exploration_std_end
        progress = min(max(env_steps, 0) / self.exploration_std_steps, 1.0)
        return self.exploration_std_start + progress * (self.exploration_std_end - self.exploration_std_start)


@dataclass
class RLEvalConfig:
    """Periodic evaluation with the deterministic residual (its mean) on a fixed set of seeds."""

    # Evaluate every N iterations and after the last one; 0 disables evaluation (and so the best checkpoint).
    freq: int = 10
    # Also evaluate before the first update: the refined policy then equals the base policy (the residual's
    # last layer starts at zero), so this row is the base's success rate.
    at_start: bool = True
    # Episodes per evaluation, run on seeds `seed, seed + 1, ..., seed + n_episodes - 1`.
    n_episodes: int = 32
    seed: int = 1_000_000
    # Parallel eval envs (in all, split over the processes like `num_envs`); `None` uses the training
    # `num_envs`. The undisturbed evaluation reuses the training vector env when this equals `num_envs`.
    num_envs: int | None = None
    # Also evaluate with the env's disturbances on (the paper's "w/" columns), in a second vector env.
    with_disturbance: bool = False
    # Which evaluation picks the kept best checkpoint: "clean" (w/o disturbances, as the paper reports) or
    # "disturbed".
    select_best_by: str = "clean"

    def __post_init__(self) -> None:
        if self.freq < 0:
            raise ValueError(f"eval.freq must be >= 0, got {self.freq}")
        if self.n_episodes < 1:
            raise ValueError(f"eval.n_episodes must be >= 1, got {self.n_episodes}")
        if self.num_envs is not None and self.num_envs < 1:
            raise ValueError(f"eval.num_envs must be >= 1 or null, got {self.num_envs}")
        if self.select_best_by not in ("clean", "disturbed"):
            raise ValueError(
                f"eval.select_best_by must be 'clean' or 'disturbed', got {self.select_best_by!r}"
            )
        if self.select_best_by == "disturbed" and not self.with_disturbance:
            raise ValueError("eval.select_best_by='disturbed' needs eval.with_disturbance=true")


@dataclass
class KORRTrainConfig:
    """`lerobot-korr-train`: refine a frozen base policy online with a `korr` residual, by PPO or TD3."""

    # The simulation to train in (`--env.type=furniture --env.task=one_leg --env.randomness=low`).
    env: envs.EnvConfig
    # The `korr` policy (`--policy.type=korr --policy.base_policy_path=<repo or dir> --policy.dynamics=...`),
    # or `--policy.path=<korr save>` (a Hub repo or a local folder, as for `lerobot-train`): refinement
    # starts from that save's weights (a fitted residual, another run's refined policy) and its config, any
    # `--policy.<field>` given beside it overriding the saved value.
    policy: PreTrainedConfig | None = None
    # The learner: "ppo" (on-policy, ResiP's settings) or "td3" (off-policy, ResFiT's, with demos in its
    # replay; needs `--policy.residual_squash=tanh`). Both train the same `korr` policy and share the
    # loop's services (rollouts, evaluation, checkpoints, metrics); each keeps its own update and state.
    algorithm: str = "ppo"
    ppo: PPOConfig = field(default_factory=PPOConfig)
    td3: TD3Config = field(default_factory=TD3Config)
    eval: RLEvalConfig = field(default_factory=RLEvalConfig)
    wandb: WandBConfig = field(default_factory=WandBConfig)
    # Run directory. An existing one is refused unless `resume=true`.
    output_dir: Path | None = None
    job_name: str | None = None
    # Continue the run in `output_dir` from its last checkpoint. The config given now must agree with the
    # saved one on every shape-defining field; other fields (e.g. `num_iterations`) may change.
    resume: bool = False
    # Seeds torch/numpy/random and the training env resets (iteration i resets env k with
    # `seed + i * num_envs + k`, whichever process steps env k).
    seed: int = 1000
    # Parallel training envs, in all: a run over several processes (torchrun / accelerate launch) gives
    # each process `num_envs / world_size` of them.
    num_envs: int = 16
    # Processes that step one trainer process's envs, that process included (it steps a share while the
    # others step theirs; several envs each). 2 fits a 2-core machine; 0 or 1 steps every env in the
    # trainer process. With several trainer processes on a machine, give each its group of cores.
    num_workers: int = 2
    # Step the envs in two groups apart, one group's physics running while the policy decides for the
    # other (docs/speed.md), in PPO's rollouts and the training-time evaluations. It needs `num_workers`
    # >= 2 (all of them env subprocesses then) and 2 envs a process; every rollout row is the sequential
    # loop's. Off by default: on a loaded 2-core machine it was not faster
    # (results/bench_train_overlap_2core.txt).
    overlap: bool = False
    # Env steps per env per iteration; `None` uses the env's `episode_length` (one full episode, as ResiP).
    # For td3 an iteration is this many vector-env steps with the updates interleaved at `td3.utd_ratio`;
    # evaluation, checkpoints and metrics rows come at iteration ends for both learners.
    steps_per_iteration: int | None = None
    # Reset all envs (with fresh seeds) at the start of every iteration, as ResiP does. This also makes a
    # resumed run continue exactly like an uninterrupted one. With `false`, episodes run across iterations.
    reset_envs_each_iteration: bool = True
    # Iterations (PPO: rollout + update; TD3: steps with interleaved updates) of the whole run.
    num_iterations: int = 1000
    # Write a checkpoint every N iterations (and at the end, on Ctrl-C and on a non-finite loss).
    save_freq: int = 10
    # Keep only the N most recent periodic checkpoints (0 keeps all). The best one is kept separately.
    keep_last_n_checkpoints: int = 3
    # Threads for torch in the trainer process (`None` leaves torch's default, one per core). Rollouts
    # are synchronous, so the env workers sit idle while the policy runs and inference can use every
    # core: on 2 cores, 2 threads ran the paper-sized diffusion base's whole loop 1.5x faster than 1 and
    # its PPO update 1.8x faster (`results/bench_train_2core.txt`). Use 1 on a machine shared with others.
    # (torchrun and accelerate launch set OMP_NUM_THREADS=1 for each process they start.)
    torch_num_threads: int | None = None
    # In a run over several processes: how long a process waits for the others at a synchronization point
    # (every rollout step, every update minibatch, checkpoints) before the job is ended with an error
    # naming the rank that fell behind. It bounds how long a hung process can stall the run; it must
    # exceed the longest wait for rank 0's file writes (a checkpoint) and the base's loading at start-up.
    distributed_timeout_s: float = 300.0

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        """The fields LeRobot's parser lets a `--<field>.path=` load from a save (`--policy.path`)."""
        return ["policy"]

    def _policy_from_save(self) -> None:
        # LeRobot's parser removes `--policy.path` (and every `--policy.*` flag) before draccus parses the
        # rest, so the save and its overrides are read from the command line here, as TrainPipelineConfig
        # does.
        from lerobot.configs import parser

        path = parser.get_path_arg("policy")
        if path is None:
            return
        overrides = parser.get_yaml_overrides("policy") + (parser.get_cli_overrides("policy") or [])
        if self.policy is not None and getattr(self.policy, "pretrained_path", None) is None:
            # The parser hands draccus no --policy.* flag once --policy.path is given, so a policy here came
            # from a --config_path file's `policy:` section; like lerobot-train, the save's config wins.
            logger.warning(
                "--policy.path=%s replaces the config file's policy section (%s policy); pass any of its "
                "fields you want to keep as --policy.<field> flags",
                path,
                self.policy.type,
            )
        self.policy = PreTrainedConfig.from_pretrained(path, cli_overrides=overrides)
        self.policy.pretrained_path = Path(path)
        # From here on a local base is its absolute folder: one named on the command line is relative to
        # the working directory, the one the save names is relative to the save.
        if any(o.startswith("--base_policy_path") for o in overrides):
            given = Path(str(self.policy.base_policy_path)).expanduser()
            if given.is_dir():
                self.policy.base_policy_path = str(given.resolve())
        elif (moved := base_beside_save(Path(path))) is not None:
            self.policy.base_policy_path = moved

    def validate(self) -> None:
        """Fill derived defaults and check cross-field constraints (called by the trainer, like LeRobot's)."""
        self._policy_from_save()
        if self.policy is None:
            raise ValueError("A policy is required: pass --policy.type=korr --policy.base_policy_path=...")
        if self.policy.type != "korr":
            raise ValueError(
                f"lerobot-korr-train trains `korr` policies, got --policy.type={self.policy.type}"
            )
        if getattr(self.policy, "base_policy_path", None) is None:
            raise ValueError(
                "--policy.base_policy_path is required (a Hub repo id or a local checkpoint dir)"
            )
        for name in ("num_envs", "num_iterations", "save_freq"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.num_workers < 0:
            raise ValueError(
                f"num_workers must be >= 0 (0 steps the envs in the trainer process), got {self.num_workers}"
            )
        if not self.distributed_timeout_s > 0:
            raise ValueError(f"distributed_timeout_s must be > 0, got {self.distributed_timeout_s}")
        if self.keep_last_n_checkpoints < 0:
            raise ValueError(f"keep_last_n_checkpoints must be >= 0, got {self.keep_last_n_checkpoints}")
        if self.steps_per_iteration is None:
            episode_length = env_episode_length(self.env)
            if episode_length is None:
                raise ValueError("steps_per_iteration is required for envs without an `episode_length`")
            self.steps_per_iteration = episode_length
        if self.steps_per_iteration < 1:
            raise ValueError(f"steps_per_iteration must be >= 1, got {self.steps_per_iteration}")
        if self.algorithm not in ALGORITHM_CHOICES:
            raise ValueError(f"algorithm must be one of {ALGORITHM_CHOICES}, got {self.algorithm!r}")
        if self.algorithm == "td3":
            self._validate_td3()
        refusal = self.overlap_refusal()
        if self.overlap and refusal is not None:
            raise ValueError(refusal)
        batch = self.num_envs * self.steps_per_iteration
        if self.algorithm == "ppo" and batch % self.ppo.num_minibatches != 0:
            raise ValueError(
                f"num_envs * steps_per_iteration = {batch} is not divisible by "
                f"ppo.num_minibatches = {self.ppo.num_minibatches}"
            )
        critic_input = getattr(self.policy, "critic_input", "state")
        if (
            self.algorithm == "ppo"
            and critic_input == "state_base_action"
            and not self.ppo.truncation_as_done
        ):
            raise ValueError(
                "policy.critic_input='state_base_action' needs ppo.truncation_as_done=true: bootstrapping a "
                "truncated episode needs V at its last observation, whose base action is never computed"
            )
        if self.policy.push_to_hub and not self.policy.repo_id:
            raise ValueError("'repo_id' argument missing. Please specify it to push the model to the hub.")
        if not self.job_name:
            self.job_name = f"{self.env.type}_{getattr(self.env, 'task', None)}_korr_{self.policy.dynamics}"
            if self.algorithm != "ppo":
                self.job_name += f"_{self.algorithm}"
        if self.output_dir is None:
            now = dt.datetime.now()
            self.output_dir = Path("outputs/train") / f"{now:%Y-%m-%d}/{now:%H-%M-%S}_{self.job_name}"
        self.output_dir = Path(self.output_dir)

    def _validate_td3(self) -> None:
        squash = getattr(self.policy, "residual_squash", "none")
        if squash != "tanh":
            raise ValueError(
                f"algorithm='td3' needs --policy.residual_squash=tanh (got {squash!r}): its deterministic "
                "actor executes a_base + action_scale * tanh(mu), bounded around the base; an unbounded mean "
                "ascending the critic's gradient has nothing to hold it near the base"
            )
        if self.td3.replay_capacity < self.num_envs:
            raise ValueError(
                f"td3.replay_capacity ({self.td3.replay_capacity}) must hold at least one transition per "
                f"env (num_envs = {self.num_envs})"
            )

    def overlap_refusal(self) -> str | None:
        """Why `overlap=true` cannot run with the rest of this config, or None if it can."""
        if self.algorithm != "ppo":
            return (
                f"overlap=true steps PPO's rollouts only; --algorithm={self.algorithm} steps every env "
                "together (pass --overlap=false)"
            )
        if min(self.num_workers, self.num_envs) < 2:
            return (
                "overlap=true needs num_workers >= 2 and num_envs >= 2 (a group of envs in a worker each), "
                f"got num_workers={self.num_workers} and num_envs={self.num_envs}"
            )
        return None

    def check_output_dir(self) -> None:
        """Refuse to start a new run in a non-empty `output_dir` (only the process that writes it checks)."""
        assert self.output_dir is not None, "call validate() first"
        # The trainers' lock file alone is left by a refused or finished-before-writing run: not a run.
        if (
            not self.resume
            and self.output_dir.is_dir()
            and any(p.name != RUN_LOCK_NAME for p in self.output_dir.iterdir())
        ):
            raise FileExistsError(
                f"Output directory {self.output_dir} already exists and resume is False. "
                "Pass --resume=true to continue that run, or choose another --output_dir."
            )

    @property
    def batch_size(self) -> int:
        """Transitions per iteration (the PPO buffer size)."""
        assert self.steps_per_iteration is not None, "call validate() first"
        return self.num_envs * self.steps_per_iteration

    def to_dict(self) -> dict[str, Any]:
        return draccus.encode(self)  # type: ignore[no-any-return]

    def save(self, path: Path) -> None:
        with open(path, "w") as f, draccus.config_type("json"):
            draccus.dump(self, f, indent=4)

    @classmethod
    def load(cls, path: Path) -> KORRTrainConfig:
        with draccus.config_type("json"):
            return draccus.parse(cls, str(path), args=[])


def base_beside_save(save_dir: Path) -> str | None:
    """The local base a `korr` save's own config.json points to, relative to the save, when that folder
    exists; None for a Hub base or one that did not move with the save."""
    config = save_dir / "config.json"
    if not config.is_file():
        return None
    reference = json.loads(config.read_text()).get("base_policy_path")
    if not isinstance(reference, str) or not reference.startswith(("./", "../")):
        return None
    candidate = (save_dir / reference).resolve()
    return str(candidate) if candidate.is_dir() else None


def env_episode_length(env_cfg: Any) -> int | None:
    """The env's episode cap: its `episode_length`, or for the furniture env (where `None` means the
    task's own cap) the task's."""
    length = getattr(env_cfg, "episode_length", None)
    if length is None and getattr(env_cfg, "type", None) == "furniture":
        from lerobot_korr.envs.tasks import TASKS

        task = TASKS.get(str(env_cfg.task))
        length = getattr(task, "episode_length", None)
    return None if length is None else int(length)


def _canonical_path(value: Any) -> Any:
    # The policy records a local base as an absolute path; a relative CLI path to the same dir is no change.
    if isinstance(value, str) and Path(value).expanduser().is_dir():
        return str(Path(value).expanduser().resolve())
    return value


def _flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(value, dict):
        flat: dict[str, Any] = {}
        for key, item in value.items():
            flat.update(_flatten(item, f"{prefix}.{key}" if prefix else str(key)))
        return flat
    return {prefix: list(value) if isinstance(value, tuple) else value}


def _resumable(name: str) -> bool:
    return any(name == field or name.startswith(field + ".") for field in RESUMABLE_FIELDS)


def resume_config_changes(saved: KORRTrainConfig, current: KORRTrainConfig) -> list[str]:
    """Fields (dotted, e.g. `policy.obs_lift_dim`) that differ between a checkpoint's config and the one a
    run resumes with, other than the `RESUMABLE_FIELDS`; each as `name (checkpoint: old, now: new)`."""
    old_flat, new_flat = _flatten(saved.to_dict()), _flatten(current.to_dict())
    changed = []
    for name in sorted(set(old_flat) | set(new_flat)):
        if _resumable(name):
            continue
        old, new = old_flat.get(name), new_flat.get(name)
        if name == "policy.base_policy_path":
            old, new = _canonical_path(old), _canonical_path(new)
        if name == "policy.base_policy_revision" and new is None:
            # The saved config pins the commit it resolved; "unspecified" now means the same base.
            continue
        if old != new:
            changed.append(f"{name} (checkpoint: {old!r}, now: {new!r})")
    return changed


def replace_env(env_cfg: envs.EnvConfig, **changes: Any) -> envs.EnvConfig:
    """A copy of an env config with some fields changed (e.g. `disturbance=True` for the eval env)."""
    valid = {f.name for f in dataclasses.fields(env_cfg)}
    return dataclasses.replace(env_cfg, **{k: v for k, v in changes.items() if k in valid})
