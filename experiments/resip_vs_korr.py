"""ResiP vs KORR vs ResiP + MLP dynamics on the committed one_leg base: the paper's Tables 1 and 2 and
Fig. 4b at the budget these machines can pay. Every stage resumes where it stopped, so the experiment
spans sessions:

    python experiments/resip_vs_korr.py train      # each variant, one after the other, --resume'd
    python experiments/resip_vs_korr.py evaluate   # base + each best policy, 4 settings, held-out seeds
    python experiments/resip_vs_korr.py report     # tables, JSON, plots, portable policies under results/
    python experiments/resip_vs_korr.py all        # the three in order

`train` runs `lerobot-korr-train` with one config file for every variant (configs/train/
korr_one_leg_low.yaml; only `policy.dynamics` / `policy.koopman_operator` differ), so the budget, seeds
and PPO settings are the same. A finished run is skipped; an interrupted one continues from its last
checkpoint. `evaluate` runs `lerobot-korr-eval` on chunks of `--chunk` episodes (an interrupted
evaluation loses at most one chunk), skips chunks that exist, refuses to pool chunks of a policy that
changed, and pools a setting's chunks into one record. `status` prints where each run and record stands.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
CONFIG = REPO / "configs" / "train" / "korr_one_leg_low.yaml"


@dataclass
class Experiment:
    """Where the experiment reads and writes, and its budget. The defaults are the committed experiment;
    the test runs the same code on a tiny base with small settings."""

    base: Path = REPO / "policies" / "dp_one_leg_low"
    runs: Path = REPO / "runs" / "resip_vs_korr"
    results: Path = REPO / "results" / "resip_vs_korr"
    policies: Path = REPO / "policies" / "refined"
    env_steps: int = 1_008_000  # per variant: 90 iterations of 16 envs x 700 steps
    num_envs: int = 16
    steps_per_iteration: int = 700  # one whole one_leg episode per env per iteration
    n_episodes: int = 200  # per policy and evaluation setting
    chunk: int = 40  # episodes per evaluation record: an interrupted evaluation loses at most one chunk
    prediction_episodes: int = 10
    horizon: int = 20
    # Extra flags: `env_flags` for every train, eval and prediction command (e.g. the test's shorter
    # episodes), `train_flags` for training only.
    env_flags: list[str] = field(default_factory=list)
    train_flags: list[str] = field(default_factory=list)
    # report: read the prediction-error and residual-size records under `results` instead of running
    # their rollouts again (minutes each on 2 cores; they change only when a variant's last checkpoint does).
    reuse_rollout_records: bool = False


def shown(path: Path) -> str:
    """A path relative to the repository when inside it (so recorded commands run from any clone)."""
    path = Path(path).resolve()
    return str(path.relative_to(REPO)) if path.is_relative_to(REPO) else str(path)


# name -> overrides of the shared config. The order is the order of training (the budget's priority):
# the stable A before the MLP, since the free A's measured trouble (docs/refinement.md, "The Koopman
# operator") makes free against stable the question the policy's default waits on.
VARIANTS: dict[str, list[str]] = {
    "resip": ["--policy.dynamics=none"],
    "korr": ["--policy.dynamics=koopman", "--policy.koopman_operator=free"],
    "korr_stable": ["--policy.dynamics=koopman", "--policy.koopman_operator=stable"],
    "resip_mlp": ["--policy.dynamics=mlp"],
}
# Issue 29's settings (docs/refinement.md, "Closing the gaps to ResiP"): the base sampled
# deterministically (DDIM, zero starting noise; results/base_sampling/), the critic on [x, a_base],
# truncation as done, a constant lr after ResiP's 5-iteration actor warm-up, 10 epochs of 4 minibatches,
# rewards scaled by the return's running std (clip 5, ResiP's), and exploration noise held over each base
# chunk on the dimensions that move the arm (not the two constant 6D-rotation entries nor the clipped
# gripper).
BASE_DET_FLAGS = [
    "--policy.base_noise_scheduler=DDIM",
    "--policy.base_num_inference_steps=16",
    "--policy.base_initial_noise=zero",
]
REFINE_FLAGS = [
    *BASE_DET_FLAGS,
    "--policy.critic_input=state_base_action",
    "--policy.exploration_noise=chunk",
    "--policy.residual_action_dims=[0,1,2,3,4,6,7]",
    "--ppo.truncation_as_done=true",
    "--ppo.lr_schedule=constant",
    "--ppo.warmup_iterations_actor=5",
    "--ppo.warmup_iterations_critic=0",
    "--ppo.update_epochs=10",
    "--ppo.num_minibatches=4",
    "--ppo.normalize_reward=true",
    "--ppo.reward_clip=5.0",
]
VARIANTS["resip_det"] = ["--policy.dynamics=none", *REFINE_FLAGS]
VARIANTS["korr_stable_det"] = ["--policy.dynamics=koopman", "--policy.koopman_operator=stable", *REFINE_FLAGS]
# Issue 30: the off-policy learner (docs/off_policy.md) on the same deterministic base, with ResFiT's
# demonstrations in the replay (`DEMOS`, collected by the `train` stage before the first TD3 run). Its
# exploration, 0.0135 of the normalized action held over each chunk on the arm's dimensions, is the
# largest size this base was measured to survive (results/exploration_noise_one_leg_low.md, setting
# det_chunk_arm: 12/64 against the base's 7/64 on the same seeds; 0.037 took it to 2/64, so ResFiT's 0.05
# would leave the critic no wins to learn from).
DEMOS = "runs/resip_vs_korr/demos/one_leg_low300"
DEMO_RELABEL_CACHE = "runs/resip_vs_korr/demo_relabel_cache"
DEMO_COMMAND = [
    "lerobot-korr-collect",
    "--task=one_leg",
    "--randomness=low",
    "--num_episodes=300",
    "--seed=1000",
    "--repo_id=local/one_leg_low300",
    f"--root={DEMOS}",
]
# The same demos with the env's progress shaping in their rewards, for the shaped TD3 variant (a replay
# refuses demos whose rewards differ from its env's); the same seeds give the same frames, so the relabel
# cache entry is shared.
DEMOS_SHAPED = "runs/resip_vs_korr/demos/one_leg_low300_shaped1"
DEMO_COMMANDS = {
    DEMOS: DEMO_COMMAND,
    DEMOS_SHAPED: [
        *(f for f in DEMO_COMMAND if not f.startswith(("--root=", "--repo_id="))),
        "--reward_shaping=1.0",
        "--repo_id=local/one_leg_low300_shaped1",
        f"--root={DEMOS_SHAPED}",
    ],
}
TD3_FLAGS = [
    *BASE_DET_FLAGS,
    "--algorithm=td3",
    "--policy.residual_squash=tanh",
    "--policy.exploration_noise=chunk",
    "--policy.residual_action_dims=[0,1,2,3,4,6,7]",
    "--td3.exploration_std_start=0.0135",
    "--td3.exploration_std_end=0.0135",
    f"--td3.demo_datasets=[{DEMOS}]",
    # Both variants relabel the same demos with the same base: the second reads the first's result. The
    # cache is committed (3.6 MB an entry, keyed on the demo frames, which differ between CPU types), so a
    # later session on a machine of the same kind skips the 35 minutes of relabelling.
    f"--td3.demo_relabel_cache={DEMO_RELABEL_CACHE}",
    # Checkpoints without the replay (a few MB, not over a hundred): a run spans sessions whose checkouts
    # keep only what was committed; a resume relabels the demos and refills the online replay.
    "--td3.checkpoint_replay=false",
]
VARIANTS["resip_td3"] = ["--policy.dynamics=none", *TD3_FLAGS]
VARIANTS["korr_stable_td3"] = ["--policy.dynamics=koopman", "--policy.koopman_operator=stable", *TD3_FLAGS]
# resip_td3 with TD3+BC's term on the demo rows (`--td3.bc_weight`): its residual at 269k env steps moved
# away from the demos' actions (results/residual_bc/resip_td3_it24_score.json). 50 is an estimate, to be
# A/B'd: the BC gradient 2 * b * gap at the demos' typical gap (~0.01 of the normalized action) matches a
# Q slope of order one (Q's spread over actions a few exploration sizes, 0.0135, apart).
VARIANTS["resip_td3_bc"] = [*VARIANTS["resip_td3"], "--td3.bc_weight=50.0"]
# resip_td3_bc started from the residual fitted to the demos (experiments/residual_bc.py fit: 107/400 against
# the deterministic base's 64 at low w/o, p = 1.3e-4), so the critic learns around a policy that already
# wins more.
RESIDUAL_BC = "runs/resip_vs_korr/residual_bc/pretrained_model"
VARIANTS["resip_td3_from_bc"] = [*VARIANTS["resip_td3_bc"], f"--policy.path={RESIDUAL_BC}"]
# resip_td3_from_bc with a tenth of its BC weight: at 50 its actor stayed on the fit (at iteration 12 it
# closed 94 % of the demo gap, as the fit did: results/residual_bc/resip_td3_from_bc_it12_score.json) and
# its 200 seeds at iteration 20 (48) were neither above nor below the fit's 54, so the critic barely moved it.
VARIANTS["resip_td3_from_bc_w5"] = [
    *VARIANTS["resip_td3"],
    "--td3.bc_weight=5.0",
    f"--policy.path={RESIDUAL_BC}",
]
# resip_td3_from_bc_w5 with the env's progress shaping (docs/world.md#reward-shaping): resip_td3_from_bc's
# critic at 246k env steps ranked the episodes that went on to win below the rest at t = 100 (AUC 0.29) and
# preferred the policy's action to the expert's on 68 % of the demo frames
# (results/td3_critic/resip_td3_from_bc_000022.json): under the success reward alone a win 300 steps ahead
# is worth 0.05. Progress is a function of the state, a target the critic can fit from the first steps.
VARIANTS["resip_td3_from_bc_w5_shaped"] = [
    *VARIANTS["resip_td3_from_bc_w5"],
    "--env.reward_shaping=1.0",
    f"--td3.demo_datasets=[{DEMOS_SHAPED}]",
]
# resip_td3_from_bc with a critic of a longer horizon: its critic at 246k env steps ranked the episodes that
# went on to win at chance or below early on (AUC 0.29 at t = 100, 0.94 at t = 300:
# results/td3_critic/resip_td3_from_bc_000022.json), where with gamma 0.99 a win 300 steps ahead is worth
# 0.05 and a 3-step target carries it back 3 steps an update. At gamma 0.998 it is worth 0.55, and 10-step
# targets carry it back 10. BC weight 50 keeps the actor on the fit, so the rollouts stay comparable.
VARIANTS["resip_td3_from_bc_long"] = [*VARIANTS["resip_td3_from_bc"], "--td3.gamma=0.998", "--td3.n_step=10"]
# resip_td3_from_bc_long with a faster actor. At ResFiT's 1e-6 its actor barely moved: by iteration 19
# (10,176 actor updates) no weight of the residual had changed by more than 0.0098, about the 0.0102 that
# Adam's steps of 1e-6 in one direction add up to, and its BC loss on the demo rows stayed where the fit
# left it (0.027, as in resip_td3_from_bc). ResFiT's rate goes with a UTD of 4 on one env; at this UTD of
# 0.25 the actor gets 16x fewer updates per env step, so 10x and 100x the rate.
VARIANTS["resip_td3_from_bc_long_lr1e5"] = [*VARIANTS["resip_td3_from_bc_long"], "--td3.lr_actor=1e-5"]
VARIANTS["resip_td3_from_bc_long_lr1e4"] = [*VARIANTS["resip_td3_from_bc_long"], "--td3.lr_actor=1e-4"]
# resip_det with the env's progress shaping (docs/world.md#reward-shaping): every step also rewards the
# increase of the threaded assembly's progress, a potential a critic can predict, where resip_det's
# critic did not predict success (results/ppo_signal/). Weight 1: all the progress is worth one success.
VARIANTS["resip_det_shaped"] = [*VARIANTS["resip_det"], "--env.reward_shaping=1.0"]
# resip_det with the residual's exploration noise at log std -2 (0.0135 of the normalized action held over
# each chunk, the largest size the deterministic base survives: results/exploration_noise_one_leg_low.md)
# instead of -3 (0.005): on the fresh policy its three rollouts' policy gradients agreed (cosines 0.21-0.44)
# where -3's did not (-0.18-0.08; results/ppo_signal/resip_det_fresh_std2_sparse.json, _sparse.json).
VARIANTS["resip_det_std2"] = [*VARIANTS["resip_det"], "--policy.init_log_std=-2.0"]
# KORR (stable A) at log std -2, beside resip_det_std2 (not trained: at -2 ResiP showed no lift by 300k env
# steps; the equal-budget KORR - ResiP comparison of issue 29 is korr_stable_det against resip_det).
VARIANTS["korr_stable_det_std2"] = [*VARIANTS["korr_stable_det"], "--policy.init_log_std=-2.0"]
# The base each variant refines, as `lerobot-korr-eval` runs it: the committed DP base as it samples
# (DDPM 16, fresh noise), or the same weights with the deterministic sampler of the issue-29 variants.
BASES = {"base": [], "base_det": BASE_DET_FLAGS}
ON_BASE_DET = (
    "resip_det",
    "korr_stable_det",
    "resip_td3",
    "korr_stable_td3",
    "resip_td3_bc",
    "resip_td3_from_bc",
    "resip_td3_from_bc_w5",
    "resip_td3_from_bc_w5_shaped",
    "resip_td3_from_bc_long",
    "resip_td3_from_bc_long_lr1e5",
    "resip_td3_from_bc_long_lr1e4",
    "resip_det_shaped",
    "resip_det_std2",
    "korr_stable_det_std2",
)
BASE_OF = {v: "base_det" for v in ON_BASE_DET}


def base_of(variant: str) -> str:
    return BASE_OF.get(variant_of(variant), "base")


LABELS = {
    "base": "DP (base)",
    "base_det": "DP (base), DDIM 16 from zero noise",
    "resip": "ResiP",
    "korr": "KORR (free A)",
    "resip_mlp": "ResiP + MLP dynamics",
    "korr_stable": "KORR (stable A)",
    "resip_det": "ResiP, issue 29 settings",
    "korr_stable_det": "KORR (stable A), issue 29 settings",
    "resip_td3": "ResiP-style residual, TD3 with demos",
    "korr_stable_td3": "KORR (stable A), TD3 with demos",
    "resip_td3_bc": "ResiP-style residual, TD3+BC with demos",
    "resip_td3_from_bc": "ResiP-style residual fitted to the demos, then TD3+BC",
    "resip_td3_from_bc_w5": "ResiP-style residual fitted to the demos, then TD3+BC, BC weight 5",
    "resip_td3_from_bc_w5_shaped": "ResiP-style residual fitted to the demos, then TD3+BC, BC weight 5, "
    "progress-shaped reward",
    "resip_td3_from_bc_long": "ResiP-style residual fitted to the demos, then TD3+BC, gamma 0.998, 10-step "
    "targets",
    "resip_td3_from_bc_long_lr1e5": "ResiP-style residual fitted to the demos, then TD3+BC, gamma 0.998, "
    "10-step targets, actor rate 1e-5",
    "resip_td3_from_bc_long_lr1e4": "ResiP-style residual fitted to the demos, then TD3+BC, gamma 0.998, "
    "10-step targets, actor rate 1e-4",
    "resip_det_shaped": "ResiP, issue 29 settings, progress-shaped reward",
    "resip_det_std2": "ResiP, issue 29 settings, exploration log std -2",
    "korr_stable_det_std2": "KORR (stable A), issue 29 settings, exploration log std -2",
}
# (randomness, disturbance): Table 1 is low w/o and w/; Table 2 is the low-trained policies at med.
SETTINGS = [("low", False), ("low", True), ("med", False), ("med", True)]
# Each variant's last checkpoint too, at Table 1's settings: the best is picked on 32 noisy episodes (a
# tie keeps the earlier one, down to iteration 0, the unrefined residual), the last shows what the whole
# budget did.
FINAL_SETTINGS = [("low", False), ("low", True)]
FINAL = "_final"
# The paper's one_leg numbers (%, 1024 rollouts each): Table 1, and Table 2's low -> med.
PAPER = {
    "base": {"low": 47.97, "med": 23.93},
    "resip": {("low", False): 98.14, ("low", True): 85.35, ("med", False): 16.41},
    "korr": {("low", False): 98.73, ("low", True): 90.38, ("med", False): 22.27},
    # Its table of non-linear dynamics (2-layer MLP), low w/o only.
    "resip_mlp": {("low", False): 97.32},
}

# Training-time evaluation picks each variant's best checkpoint: 32 clean episodes on the trainer's eval
# seeds (1,000,000+) every 10 iterations. Disturbed evaluation is left to `evaluate` (it would double the
# cost of training-time evaluation).
TRAIN_FLAGS = [
    "--num_workers=2",
    "--eval.freq=10",
    "--eval.n_episodes=32",
    "--eval.with_disturbance=false",
    "--save_freq=2",
    "--keep_last_n_checkpoints=2",
    "--torch_num_threads=1",
    "--seed=1000",
]
EVAL_SEED = 500_000  # held out: demos use 1000+, training evaluations 1,000,000+, the base table 100,000+


def run_dir(exp: Experiment, variant: str) -> Path:
    return exp.runs / variant


def iterations_for(exp: Experiment) -> int:
    return math.ceil(exp.env_steps / (exp.num_envs * exp.steps_per_iteration))


def train_command(exp: Experiment, variant: str, resume: bool) -> list[str]:
    return [
        str(BIN / "lerobot-korr-train"),
        f"--config_path={shown(CONFIG)}",
        f"--policy.base_policy_path={shown(exp.base)}",
        *VARIANTS[variant],
        *TRAIN_FLAGS,
        f"--num_envs={exp.num_envs}",
        f"--steps_per_iteration={exp.steps_per_iteration}",
        f"--num_iterations={iterations_for(exp)}",
        f"--output_dir={shown(run_dir(exp, variant))}",
        f"--job_name=resip_vs_korr_{variant}",
        *exp.env_flags,
        *exp.train_flags,
        f"--resume={'true' if resume else 'false'}",
    ]


def _metrics(exp: Experiment, variant: str) -> list[dict[str, Any]]:
    path = run_dir(exp, variant) / "metrics.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def trained_iterations(exp: Experiment, variant: str) -> int:
    last = run_dir(exp, variant) / "checkpoints" / "last"
    return int(last.resolve().name) if last.exists() else 0


def training_done(exp: Experiment, variant: str) -> bool:
    return trained_iterations(exp, variant) >= iterations_for(exp)


def _run(command: list[str]) -> None:
    print("+", " ".join(command), flush=True)
    done = subprocess.run(command, cwd=REPO)
    if done.returncode != 0:
        sys.exit(done.returncode)


def demo_dataset_of(variant: str) -> str | None:
    """The demo dataset a variant's replay reads: its last `--td3.demo_datasets` flag, as draccus takes it."""
    flags = [f for f in VARIANTS[variant] if f.startswith("--td3.demo_datasets=")]
    return flags[-1].split("=", 1)[1].strip("[]") if flags else None


def collect_demos(exp: Experiment, variant: str) -> None:
    """The demonstrations a TD3 variant's replay reads, collected once (the same 300 expert episodes for
    every run: `lerobot-korr-collect` is deterministic in its seeds)."""
    demos = demo_dataset_of(variant)
    if demos is None or (REPO / demos / "meta" / "info.json").exists():
        return
    command = DEMO_COMMANDS[demos]
    _run([str(BIN / command[0]), *command[1:]])


def train(exp: Experiment, variants: list[str]) -> None:
    for variant in variants:
        if training_done(exp, variant):
            print(f"{variant}: done ({trained_iterations(exp, variant)} iterations)")
            continue
        collect_demos(exp, variant)
        resume = (run_dir(exp, variant) / "checkpoints" / "last").exists()
        _run(train_command(exp, variant, resume))


def best_policy(exp: Experiment, variant: str) -> Path:
    return run_dir(exp, variant) / "best" / "pretrained_model"


def final_policy(exp: Experiment, variant: str) -> Path:
    return run_dir(exp, variant) / "checkpoints" / f"{iterations_for(exp):06d}" / "pretrained_model"


# A mid-run checkpoint evaluated for a short A/B (`evaluate --checkpoint=N`): `<variant>_it<N>`.
AT_ITERATION = re.compile(r"^(?P<variant>.+)_it(?P<iteration>\d+)$")


def checkpoint_name(variant: str, iteration: int) -> str:
    return f"{variant}_it{iteration}"


def variant_of(name: str) -> str:
    """The variant a policy's name belongs to: `resip`, `resip_final` and `resip_it28` are all resip's."""
    match = AT_ITERATION.match(name)
    return match["variant"] if match else name.removesuffix(FINAL)


def checkpoint_policy(exp: Experiment, variant: str, iteration: int) -> Path:
    """Checkpoint `iteration` of `variant`'s policy, kept in <run>/evaluated/<iteration>/pretrained_model:
    the run rotates its checkpoints away as it goes on, and the evaluation's chunks must stay one policy's.
    The copy sits as deep as the checkpoint, so the base it names relative to itself is the same folder."""
    kept = run_dir(exp, variant) / "evaluated" / f"{iteration:06d}" / "pretrained_model"
    if kept.exists():
        return kept
    source = run_dir(exp, variant) / "checkpoints" / f"{iteration:06d}" / "pretrained_model"
    if not source.exists():
        have = sorted(p.name for p in (run_dir(exp, variant) / "checkpoints").glob("[0-9]*"))
        raise SystemExit(
            f"--checkpoint={iteration}: {shown(source)} does not exist and was not kept as {shown(kept)}; "
            f"{variant}'s checkpoints: {', '.join(have) or 'none'}"
        )
    tmp = kept.with_name(f".tmp-{kept.name}")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(source, tmp)
    tmp.rename(kept)
    return kept


def setting_name(randomness: str, disturbed: bool) -> str:
    return f"{randomness}_{'w' if disturbed else 'wo'}"


def record_path(exp: Experiment, name: str, randomness: str, disturbed: bool) -> Path:
    return exp.results / "eval" / f"{name}_{setting_name(randomness, disturbed)}.json"


def chunk_path(exp: Experiment, name: str, randomness: str, disturbed: bool, start: int) -> Path:
    return exp.results / "eval" / "chunks" / f"{name}_{setting_name(randomness, disturbed)}_{start}.json"


def residual_is_zero(policy: Path) -> bool:
    """Whether the korr save's residual mean is 0 for every input (its actor's last layer is all zeros,
    as a fresh residual's is): its deterministic episodes are then the base's own."""
    from safetensors.torch import load_file

    weights = load_file(policy / "model.safetensors")
    layers = sorted(
        int(k.split(".")[1]) for k in weights if k.startswith("actor_mean.") and k.endswith("weight")
    )
    if not layers:
        raise ValueError(f"{shown(policy)} has no actor_mean layers: not a korr save")
    last = f"actor_mean.{layers[-1]}"
    bias = weights.get(f"{last}.bias")
    return not weights[f"{last}.weight"].any() and (bias is None or not bias.any())


def best_is_base(exp: Experiment, variant: str) -> bool:
    """Whether `variant` has a best checkpoint and its residual is exactly zero (it is the base)."""
    best = best_policy(exp, variant)
    return best.exists() and residual_is_zero(best)


def policies_to_evaluate(exp: Experiment, variants: list[str]) -> dict[str, tuple[Path, list]]:
    """name -> (policy, settings): the base, and the last and the best policy of each variant whose
    training is done (a best found halfway may still change). A best whose residual is exactly zero (the
    start, iteration 0) is the base and is not evaluated again; the table shows the base's row for it."""
    found: dict[str, tuple[Path, list]] = {"base": (exp.base, SETTINGS)}
    for variant in variants:
        found.setdefault(base_of(variant), (exp.base, SETTINGS))
    for variant in variants:
        if training_done(exp, variant) and best_policy(exp, variant).exists():
            found[variant + FINAL] = (final_policy(exp, variant), FINAL_SETTINGS)
            if best_is_base(exp, variant):
                print(
                    f"{variant}: its best has a zero residual ({base_of(variant)}'s episodes); "
                    "not evaluated again"
                )
            else:
                found[variant] = (best_policy(exp, variant), SETTINGS)
        else:
            done, total = trained_iterations(exp, variant), iterations_for(exp)
            print(f"{variant}: {done}/{total} iterations; its policies are evaluated when training ends")
    return found


def check_fingerprint(exp: Experiment, name: str, policy: Path) -> str:
    """The chunks of `name` measure one policy: its fingerprint is recorded beside them at the first chunk,
    and a changed policy is refused (its chunks would be pooled with the old one's)."""
    from lerobot_korr.rl.evaluation import recorded_fingerprint

    path = exp.results / "eval" / "chunks" / f"{name}.fingerprint.json"
    now, saved = recorded_fingerprint(path, policy, shown(policy))
    if saved["sha256"] != now:
        raise SystemExit(
            f"{shown(policy)} is not the policy whose chunks are in {shown(path.parent)} (sha256 "
            f"{now[:12]}, recorded {saved['sha256'][:12]}). Move the {name}_* chunks and {path.name} away "
            "before evaluating the new one."
        )
    return now


def evaluate(
    exp: Experiment, variants: list[str], only: list[str] | None = None, checkpoint: int | None = None
) -> None:
    """Each policy in its settings (`only`: those named, e.g. ["low_wo"]). Within a setting the policies
    take turns chunk by chunk, so an interrupted evaluation leaves them paired on the same seeds; a
    setting's record pools its chunks. With `checkpoint`, the variants' checkpoint of that iteration
    instead of their best and last (a short A/B while the runs go on), with their bases."""
    from lerobot_korr.rl.evaluation import pooled_record, write_json_record

    if checkpoint is None:
        found = policies_to_evaluate(exp, variants)
    else:
        found = {b: (exp.base, SETTINGS) for b in dict.fromkeys(base_of(v) for v in variants)}
        for v in variants:
            found[checkpoint_name(v, checkpoint)] = (checkpoint_policy(exp, v, checkpoint), FINAL_SETTINGS)
    for randomness, disturbed in SETTINGS:
        if only is not None and setting_name(randomness, disturbed) not in only:
            continue
        todo = {}
        for name, (policy, settings) in found.items():
            out = record_path(exp, name, randomness, disturbed)
            if (randomness, disturbed) not in settings or (
                out.exists() and json.loads(out.read_text())["episodes"] == exp.n_episodes
            ):
                continue
            todo[name] = (policy, out, check_fingerprint(exp, name, policy))
        starts = range(EVAL_SEED, EVAL_SEED + exp.n_episodes, exp.chunk)
        for start in starts:
            for name, (policy, _, _) in todo.items():
                chunk = chunk_path(exp, name, randomness, disturbed, start)
                if chunk.exists():
                    continue
                _run(
                    [
                        str(BIN / "lerobot-korr-eval"),
                        f"--policy.path={shown(policy)}",
                        *BASES.get(name, []),
                        "--env.task=one_leg",
                        f"--env.randomness={randomness}",
                        f"--env.disturbance={'true' if disturbed else 'false'}",
                        f"--seed={start}",
                        f"--n_episodes={min(exp.chunk, EVAL_SEED + exp.n_episodes - start)}",
                        "--torch_num_threads=1",
                        *exp.env_flags,
                        f"--output={shown(chunk)}",
                    ]
                )
        for name, (_, out, sha256) in todo.items():
            chunks = [chunk_path(exp, name, randomness, disturbed, start) for start in starts]
            if all(chunk.exists() for chunk in chunks):
                pooled = pooled_record([json.loads(chunk.read_text()) for chunk in chunks])
                write_json_record(out, {**pooled, "policy_sha256": sha256})


def _cell(record: dict[str, Any] | None) -> str:
    if record is None:
        return "—"
    lo, hi = record["ci95"]
    return f"{100 * record['success']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}] (n={record['episodes']})"


def _paper(name: str, randomness: str, disturbed: bool) -> str:
    if name == "base":
        # One DP number per level in the paper, spanning its w/o and w/ columns.
        value = None if disturbed else PAPER["base"].get(randomness)
    else:
        value = PAPER.get(name, {}).get((randomness, disturbed))
    return "—" if value is None else f"{value:.2f}"


def training_summary(exp: Experiment, variant: str) -> dict[str, Any]:
    rows = _metrics(exp, variant)
    train_rows = [r for r in rows if r["iteration"] > 0]
    evals = [(r["env_steps"], r["eval/success_rate"]) for r in rows if r.get("eval/success_rate") is not None]
    kl = [r["ppo/approx_kl"] for r in train_rows if r.get("ppo/approx_kl") is not None]
    memory = [
        (r["memory/trainer_rss_mb"], r["memory/workers_rss_mb"])
        for r in train_rows
        if r.get("memory/trainer_rss_mb") is not None
    ]
    best_info = run_dir(exp, variant) / "best" / "eval_info.json"

    def first_last(key: str) -> list[float] | None:
        values = [r[key] for r in train_rows if r.get(key) is not None]
        return [values[0], values[-1]] if values else None

    epochs = [r["ppo/epochs"] for r in train_rows if r.get("ppo/epochs") is not None]
    return {
        "iterations": trained_iterations(exp, variant),
        "env_steps": train_rows[-1]["env_steps"] if train_rows else 0,
        # Summed per iteration: a resumed run's clock restarts, these do not.
        "wall_s": round(
            sum(r["rollout_s"] + r["update_s"] + (r.get("eval/time_s") or 0) for r in train_rows), 1
        ),
        "eval_curve": evals,
        "best": json.loads(best_info.read_text()) if best_info.exists() else None,
        "max_approx_kl": max(kl) if kl else None,
        # How many of the `update_epochs` ran before the KL early stop, on average (PPO's runs only).
        "mean_ppo_epochs": sum(epochs) / len(epochs) if epochs else None,
        "train_success": [
            sum((r.get("train/success_rate") or 0) * r.get("train/episodes", 0) for r in train_rows),
            sum(r.get("train/episodes", 0) for r in train_rows),
        ]
        if train_rows
        else None,
        "dynamics_loss_first_last": first_last("loss/dynamics"),
        "spectral_radius_a_first_last": first_last("dynamics/spectral_radius_a"),
        # Scale-free (1.0: no better than predicting the targets' mean); runs older than the metric (KORR
        # with the free A) do not have it.
        "dynamics_relative_error_first_last": first_last("dynamics/relative_error"),
        "rss_mb_first_last": [memory[0], memory[-1]] if memory else None,
        "rss_mb_peak": [max(m[0] for m in memory), max(m[1] for m in memory)] if memory else None,
        "command": " ".join(["lerobot-korr-train", *train_command(exp, variant, resume=True)[1:]]),
    }


def plot_success(summaries: dict[str, dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for variant, summary in summaries.items():
        curve = summary["eval_curve"]
        if curve:
            ax.plot([s for s, _ in curve], [100 * v for _, v in curve], "o-", ms=3, label=LABELS[variant])
    ax.set_xlabel("training env steps")
    ax.set_ylabel("success (%), training-time evaluation")
    ax.set_title("one_leg low, w/o disturbance: refinement of the committed DP base", fontsize=9)
    ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)
    if ax.lines:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def export_policy(exp: Experiment, variant: str) -> Path | None:
    """`variant`'s best residual as a portable korr save under policies/refined/<variant>, and its last as
    policies/refined/<variant>_final (the base is recorded relative to the folder, so a clone anywhere
    loads them). Returns the best's folder."""
    from lerobot_korr.policy.modeling_korr import KORRPolicy

    if not best_policy(exp, variant).exists() or not training_done(exp, variant):
        return None  # a best found halfway may still change
    sources = {variant: best_policy(exp, variant), variant + FINAL: final_policy(exp, variant)}
    for name, source in sources.items():
        if not source.exists():
            continue
        target = exp.policies / name
        tmp = target.with_name(f".tmp-{name}")
        shutil.rmtree(tmp, ignore_errors=True)
        KORRPolicy.from_pretrained(source).save_pretrained(tmp)
        if same_save(tmp, target):
            shutil.rmtree(tmp)  # keep the committed bytes: a report run again changes nothing
            continue
        shutil.rmtree(target, ignore_errors=True)
        tmp.rename(target)
    return exp.policies / variant


def same_save(new: Path, old: Path) -> bool:
    """Whether two policy folders hold the same files with the same contents, reading each
    model.safetensors for its tensors and metadata: safetensors writes its metadata in a varying order, so
    the bytes of an equal save differ."""
    import torch
    from safetensors import safe_open

    if not old.is_dir() or sorted(p.name for p in new.iterdir()) != sorted(p.name for p in old.iterdir()):
        return False
    for file in new.iterdir():
        if file.name != "model.safetensors":
            if file.read_bytes() != (old / file.name).read_bytes():
                return False
            continue
        with safe_open(file, "pt") as a, safe_open(old / file.name, "pt") as b:
            if a.metadata() != b.metadata() or sorted(a.keys()) != sorted(b.keys()):
                return False
            if not all(torch.equal(a.get_tensor(k), b.get_tensor(k)) for k in a.keys()):
                return False
    return True


def _table(names: list[str], variants: list[str], records: dict, summaries: dict) -> str:
    lines = [
        "# ResiP vs KORR on one_leg (trained at low, w/o disturbance)",
        "",
        f"Success % [95 % Wilson CI] (episodes), seeds {EVAL_SEED}+ (held out from training and selection).",
        "The paper's number (1024 rollouts, hundreds of millions of env steps) beside ours; it gives one",
        "DP number per level (across w/o and w/), and the MLP's from its table of non-linear dynamics.",
        "",
        "| policy | env steps | low w/o | paper | low w/ | paper | med w/o (Table 2) | paper | med w/ |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name in names:
        variant = variant_of(name)
        if name in BASES:
            steps = "0"
        elif match := AT_ITERATION.match(name):
            steps = f"{int(match['iteration']) * env_steps_per_iteration(summaries[variant]):,}"
        else:
            steps = f"{summaries[variant]['env_steps']:,}"
        cells = []
        # A zero-residual best is the base (policies_to_evaluate does not evaluate it): its row is the base's.
        best_is_base = name in summaries and summaries[name].get("best_is_base")
        same = base_of(variant) if best_is_base else name
        for r, d in SETTINGS:
            cells.append(_cell(records.get((same, r, d))))
            if (r, d) != ("med", True):
                cells.append(_paper(variant, r, d) if name == variant else "")
        lines.append(f"| {_row_label(name, summaries)} | {steps} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## Training (seed 1000, one_leg low w/o disturbance)",
        "",
        "Training-time evaluation: 32 clean episodes on seeds 1,000,000+ every 10 iterations; the best of",
        "them (a tie keeps the earlier) and the last checkpoint are the policies evaluated above. Training",
        "episodes are the PPO rollouts (sampled residual). Wall time sums the iterations' own clocks.",
        "",
        "| variant | iterations | wall (h) | training episodes won | best (iteration: eval success) "
        "| PPO epochs run (mean) | max approx KL | dynamics loss first → last "
        "| dynamics error / target variance first → last "
        "| spectral radius of A first → last | trainer RSS MB first → last (peak) "
        "| last residual's mean / its std (pos, rot, grip) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name in variants:
        t = summaries[name]
        if not t["iterations"]:
            continue  # defined, not trained yet
        best = t["best"]
        won = f"{t['train_success'][0]:.0f} / {t['train_success'][1]}" if t["train_success"] else "—"
        best_cell = f"{best['iteration']}: {100 * best['eval/success_rate']:.1f} %" if best else "—"
        kl = f"{t['max_approx_kl']:.3f}" if t["max_approx_kl"] is not None else "—"
        epochs = f"{t['mean_ppo_epochs']:.1f}" if t["mean_ppo_epochs"] is not None else "—"
        rss = "—"
        if t["rss_mb_first_last"]:
            trainer = [t["rss_mb_first_last"][0][0], t["rss_mb_first_last"][1][0]]
            rss = f"{_pair(trainer, '.0f')} ({t['rss_mb_peak'][0]:.0f})"
        dynamics = _pair(t["dynamics_loss_first_last"], ".4f")
        relative = _pair(t.get("dynamics_relative_error_first_last"), ".3g")
        radius = _pair(t["spectral_radius_a_first_last"], ".2f")
        size = t.get("residual_size_last")
        size_cell = ", ".join(f"{v:.2f}" for v in size["mean_over_std"].values()) if size else "—"
        lines.append(
            f"| {LABELS[name]} | {t['iterations']} | {t['wall_s'] / 3600:.2f} | {won} | {best_cell} "
            f"| {epochs} | {kl} "
            f"| {dynamics} | {relative} | {radius} | {rss} | {size_cell} |"
        )
    return "\n".join(lines) + "\n"


def paired_comparisons(names: list[str], records: dict) -> list[dict[str, Any]]:
    """Every evaluated policy against the base, and the variants' last checkpoints against each other
    (each against those trained before it, ResiP first), in each setting both were evaluated in: the
    same seeds, episode by episode."""
    from lerobot_korr.rl.evaluation import paired_comparison

    pairs = [(name, "base") for name in names if name != "base"]
    # A variant on the deterministic base against that base too: the refinement's own gain.
    pairs += [(name, base_of(name)) for name in names if base_of(name) not in ("base", name)]
    lasts = [name for name in names if name.endswith(FINAL)]
    pairs += [(later, earlier) for i, later in enumerate(lasts) for earlier in lasts[:i]]
    found = []
    for policy, against in pairs:
        for r, d in SETTINGS:
            if (policy, r, d) in records and (against, r, d) in records:
                counts = paired_comparison(records[(policy, r, d)], records[(against, r, d)])
                found.append(
                    {
                        "policy": policy,
                        "against": against,
                        "randomness": r,
                        "disturbance": d,
                        "episodes": counts["episodes"],
                        "both": counts["both"],
                        "only_policy": counts["only_first"],
                        "only_against": counts["only_second"],
                        "neither": counts["neither"],
                        "mcnemar_exact_p": counts["mcnemar_exact_p"],
                    }
                )
    return found


def _paired_table(comparisons: list[dict[str, Any]], summaries: dict) -> str:
    lines = [
        "",
        "## Paired on the same seeds",
        "",
        "Episode by episode on the same seeds: won by both, by the policy only, by the one it is compared",
        "with only, and the exact two-sided McNemar p-value (a binomial test on the episodes only one won).",
        "Settings where neither policy won an episode are left out (in summary.json, p = 1). The base",
        "samples its diffusion noise per episode, so even a zero residual wins another set of episodes",
        "than the base does: a row of a zero-residual best against the base shows that noise.",
        "",
        "| policy | against | setting | both | policy only | against only | neither | p |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for c in comparisons:
        if c["neither"] == c["episodes"]:
            continue
        setting = f"{c['randomness']} {'w/' if c['disturbance'] else 'w/o'}"
        lines.append(
            f"| {_row_label(c['policy'], summaries)} | {_row_label(c['against'], summaries)} | {setting} "
            f"| {c['both']} | {c['only_policy']} | {c['only_against']} | {c['neither']} "
            f"| {c['mcnemar_exact_p']:.3g} |"
        )
    return "\n".join(lines) + "\n"


def env_steps_per_iteration(summary: dict[str, Any]) -> int:
    """Env steps per iteration of a variant's run, from its training summary."""
    return summary["env_steps"] // max(summary["iterations"], 1)


def _row_label(name: str, summaries: dict) -> str:
    variant = variant_of(name)
    if name in BASES:
        return LABELS[name]
    if match := AT_ITERATION.match(name):
        return f"{LABELS[variant]}, iteration {match['iteration']}"
    if name != variant:
        return f"{LABELS[variant]}, last (iteration {summaries[variant]['iterations']})"
    best = summaries[variant]["best"]
    if not best:
        return LABELS[variant]
    zero = ", zero residual: the base" if summaries[variant].get("best_is_base") else ""
    return f"{LABELS[variant]}, best (iteration {best['iteration']}{zero})"


def _pair(values: list[float] | None, fmt: str) -> str:
    return "—" if not values else f"{values[0]:{fmt}} → {values[1]:{fmt}}"


def prediction_error(exp: Experiment, variants: list[str]) -> dict[str, Any] | None:
    """Fig. 4b: the dynamics model of each variant's last checkpoint, the one trained longest (a best
    picked on success may be the untrained iteration 0), on held-out rollouts of the first of them."""
    with_dynamics = [
        v for v in variants if "--policy.dynamics=none" not in VARIANTS[v] and final_policy(exp, v).exists()
    ]
    if not with_dynamics:
        return None
    out = exp.results / "prediction_error.json"
    if exp.reuse_rollout_records:
        return json.loads(out.read_text()) if out.exists() else None
    _run(
        [
            str(BIN / "lerobot-korr-prediction-error"),
            "--policies=[" + ",".join(shown(final_policy(exp, v)) for v in with_dynamics) + "]",
            "--env.task=one_leg",
            "--env.randomness=low",
            "--seed=300000",
            f"--n_episodes={exp.prediction_episodes}",
            f"--horizon={exp.horizon}",
            "--torch_num_threads=1",
            *exp.env_flags,
            f"--output={shown(out)}",
            f"--plot={shown(exp.results / 'prediction_error.png')}",
        ]
    )
    return json.loads(out.read_text())


def residual_sizes(exp: Experiment, variants: list[str]) -> dict[str, Any] | None:
    """experiments/residual_size.py on the last and the best policy of each trained variant."""
    done = [v for v in variants if training_done(exp, v)]
    policies = [p for v in done for p in (final_policy(exp, v), best_policy(exp, v)) if p.exists()]
    if not policies:
        return None
    out = exp.results / "residual_size.json"
    if exp.reuse_rollout_records:
        return json.loads(out.read_text()) if out.exists() else None
    _run(
        [
            sys.executable,
            shown(REPO / "experiments" / "residual_size.py"),
            "--policies=" + ",".join(shown(p) for p in policies),
            "--seed=300000",
            "--n_episodes=2",
            *(flag for flag in exp.env_flags if flag.startswith("--env.episode_length=")),
            f"--output={shown(out)}",
        ]
    )
    return json.loads(out.read_text())


def evaluated_checkpoints(exp: Experiment, variant: str) -> list[str]:
    """The names of `variant`'s mid-run checkpoints that `evaluate --checkpoint` recorded, in order."""
    found = {
        int(m["iteration"])
        for p in (exp.results / "eval").glob(f"{variant}_it*.json")
        if (m := AT_ITERATION.match(p.stem.rsplit("_", 2)[0])) and m["variant"] == variant
    }
    return [checkpoint_name(variant, n) for n in sorted(found)]


def report(exp: Experiment, variants: list[str]) -> None:
    from lerobot_korr.rl.evaluation import git_revision, machine_description

    exp.results.mkdir(parents=True, exist_ok=True)
    bases = list(dict.fromkeys(["base", *(base_of(v) for v in variants)]))
    names = list(bases)
    for v in variants:
        # A run still going has no best or last evaluated yet: only its evaluated checkpoints are rows.
        if training_done(exp, v):
            names += [v, v + FINAL]
        names += evaluated_checkpoints(exp, v)
    records = {
        (name, r, d): json.loads(p.read_text())
        for name in names
        for r, d in SETTINGS
        if (p := record_path(exp, name, r, d)).exists()
    }
    summaries = {v: training_summary(exp, v) for v in variants}
    for v in variants:
        summaries[v]["best_is_base"] = best_is_base(exp, v)
    sizes = residual_sizes(exp, variants)
    for v in variants:
        final = shown(final_policy(exp, v))
        summaries[v]["residual_size_last"] = next(
            (p for p in (sizes or {}).get("policies", []) if p["policy"] == final), None
        )
    comparisons = paired_comparisons(names, records)
    tables = _table(names, variants, records, summaries) + _paired_table(comparisons, summaries)
    (exp.results / "tables.md").write_text(tables)
    plot_success(summaries, exp.results / "success_vs_env_steps.png")
    summary = {
        "evaluations": [
            {"policy": name, **{k: v for k, v in rec.items() if not k.startswith("episode_")}}
            for (name, _, _), rec in records.items()
        ],
        "paired_comparisons": comparisons,
        "training": summaries,
        "prediction_error": prediction_error(exp, variants),
        "exported_policies": {
            name: shown(exp.policies / name)
            for v in variants
            if export_policy(exp, v) is not None
            for name in (v, v + FINAL)
            if (exp.policies / name).exists()
        },
        "paper": {k: {str(kk): vv for kk, vv in v.items()} for k, v in PAPER.items()},
        "git_revision": git_revision(REPO),
        "machine": machine_description(),
    }
    tmp = exp.results / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=1))
    tmp.replace(exp.results / "summary.json")
    print((exp.results / "tables.md").read_text())


def status(exp: Experiment, variants: list[str]) -> None:
    for variant in variants:
        done = trained_iterations(exp, variant)
        print(f"{variant}: {done}/{iterations_for(exp)} iterations in {shown(run_dir(exp, variant))}")
    evaluated = [(b, SETTINGS) for b in dict.fromkeys(["base", *(base_of(v) for v in variants)])]
    for variant in variants:
        evaluated += [(variant + FINAL, FINAL_SETTINGS), (variant, SETTINGS)]
    for name, settings in evaluated:
        is_base = name in variants and best_is_base(exp, name)
        for r, d in settings:
            p = record_path(exp, name, r, d)
            if not p.exists() and is_base:
                print(f"  eval {name} {r} {'w/' if d else 'w/o'}: the base's (its best has a zero residual)")
                continue
            if p.exists():
                state = f"{json.loads(p.read_text())['episodes']} episodes"
            else:
                done = list((p.parent / "chunks").glob(f"{p.stem}_*.json"))
                episodes = sum(json.loads(c.read_text())["episodes"] for c in done)
                state = f"missing ({episodes} of {exp.n_episodes} episodes in chunks)" if done else "missing"
            print(f"  eval {name} {r} {'w/' if d else 'w/o'}: {state}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("stage", choices=["train", "evaluate", "report", "all", "status"])
    parser.add_argument(
        "--variants",
        default=",".join(VARIANTS),
        help="comma-separated. The base is evaluated and reported with any of them; `--variants=base` "
        "names it alone (its evaluation needs no training, so it can run beside the variants' training)",
    )
    defaults = Experiment()
    for name in ("base", "runs", "results", "policies"):
        parser.add_argument(f"--{name}", type=Path, default=getattr(defaults, name))
    for name in (
        "env_steps",
        "num_envs",
        "steps_per_iteration",
        "n_episodes",
        "chunk",
        "prediction_episodes",
        "horizon",
    ):
        parser.add_argument(f"--{name}", type=int, default=getattr(defaults, name))
    parser.add_argument(
        "--settings",
        help="evaluate: only these settings, comma-separated, of "
        + ", ".join(setting_name(r, d) for r, d in SETTINGS),
    )
    parser.add_argument(
        "--checkpoint",
        type=int,
        help="evaluate: the variants' checkpoint of this iteration (kept under <run>/evaluated/), at low w/o "
        "and w/ or --settings, beside their bases, instead of their best and last: a short A/B mid-run",
    )
    parser.add_argument(
        "--reuse_rollout_records",
        action="store_true",
        help="report: read results/.../prediction_error.json and residual_size.json instead of running "
        "their rollouts again",
    )
    parser.add_argument("--env_flags", type=shlex.split, default=[], help="for every command, one string")
    parser.add_argument("--train_flags", type=shlex.split, default=[], help="for training, one string")
    args = parser.parse_args(argv)
    variants = [] if args.variants == "base" else args.variants.split(",")
    unknown = sorted(set(variants) - set(VARIANTS))
    if unknown:
        parser.error(f"unknown variants {unknown}; valid: {', '.join(VARIANTS)}, or base alone")
    only = None if args.settings is None else args.settings.split(",")
    valid = [setting_name(r, d) for r, d in SETTINGS]
    if only is not None and sorted(set(only) - set(valid)):
        parser.error(f"unknown settings {sorted(set(only) - set(valid))}; valid: {', '.join(valid)}")
    skip = ("stage", "variants", "settings", "checkpoint")
    exp = Experiment(**{k: v for k, v in vars(args).items() if k not in skip})
    if args.stage == "status":
        status(exp, variants)
    if args.stage in ("train", "all"):
        train(exp, variants)
    if args.stage in ("evaluate", "all"):
        evaluate(exp, variants, only, args.checkpoint)
    if args.stage in ("report", "all"):
        report(exp, variants)


if __name__ == "__main__":
    main()
