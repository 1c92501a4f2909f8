"""The training loop: setup, the iterations of the learner `cfg.algorithm` names (`algorithms/`: PPO's
rollout + GAE + update, or TD3's steps with interleaved updates), evaluation and the best policy, atomic
checkpoints, metrics, resume, Ctrl-C, the run lock, distribution and the Hub push. The learner is built
once at start; everything here is shared by all of them."""

from __future__ import annotations

import contextlib
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import torch
from tqdm import tqdm

from lerobot_korr.rl.algorithms import Algorithm, algorithm_class, episode_stats_row
from lerobot_korr.rl.buffer import RolloutBuffer
from lerobot_korr.rl.checkpoint import (
    BEST_DIR,
    CHECKPOINTS_DIR,
    PRETRAINED_DIR,
    TRAINING_STATE_DIR,
    CheckpointError,
    atomic_write_dir,
    check_writable,
    last_checkpoint,
    load_training_state,
    lock_run_dir,
    prune_checkpoints,
    rng_state,
    save_training_state,
    set_rng_state,
    update_last_link,
)
from lerobot_korr.rl.config import (
    RESUMABLE_FIELDS,
    TRAIN_CONFIG_NAME,
    KORRTrainConfig,
    base_beside_save,
    env_episode_length,
    replace_env,
    resume_config_changes,
)
from lerobot_korr.rl.distributed import Distributed
from lerobot_korr.rl.features import check_env_spaces, check_features
from lerobot_korr.rl.memory import resident_memory_mb
from lerobot_korr.rl.metrics import CURVE_PNG, MetricsWriter, WandBRun, plot_training_curve
from lerobot_korr.rl.normalize import RewardNormalizer
from lerobot_korr.rl.rollout import (
    EpisodeStats,
    NonFiniteError,
    RolloutCollector,
    RolloutInterrupted,
    evaluate,
)
from lerobot_korr.rl.stop import StopFlag
from lerobot_korr.rl.update import Optimizers

logger = logging.getLogger(__name__)

PolicyFactory = Callable[[KORRTrainConfig, Path | None], Any]
# (env config, num_envs, num_workers) -> vector env; called with `overlap=True` as well when the run
# overlaps, and then it must return a vector env that steps groups apart (`make_vector_env`'s).
EnvFactory = Callable[..., Any]


# ----------------------------------------------------------------------------------------------------------
# Construction of the policy and the envs (replaceable, so the loop is testable with small stand-ins).


def default_make_policy(cfg: KORRTrainConfig, pretrained_dir: Path | None) -> Any:
    """A fresh `KORRPolicy` around the configured base, or the one saved in a checkpoint."""
    from lerobot_korr.policy.modeling_korr import KORRPolicy

    if pretrained_dir is not None:
        return KORRPolicy.from_pretrained(pretrained_dir, config=cfg.policy)
    return KORRPolicy(cfg.policy)


def default_make_env(env_cfg: Any, num_envs: int, num_workers: int, overlap: bool = False) -> Any:
    from lerobot_korr.envs import make_vector_env

    return make_vector_env(env_cfg, num_envs=num_envs, num_workers=num_workers, overlap=overlap)


def save_policy_dir(policy: Any, directory: Path, cfg: KORRTrainConfig) -> None:
    """Write a loadable policy dir: weights+config (`save_pretrained`), processors, and the train config."""
    directory.mkdir(parents=True, exist_ok=True)
    policy.save_pretrained(directory)
    processors = getattr(policy, "make_processors", None)
    if processors is None:
        with contextlib.suppress(ImportError):
            from lerobot_korr.policy.processor_korr import make_korr_pre_post_processors

            if getattr(policy.config, "type", None) == "korr":

                def processors() -> Any:
                    return make_korr_pre_post_processors(policy.config)

    if processors is not None:
        for pipeline in processors():
            pipeline.save_pretrained(directory)
    cfg.save(directory / TRAIN_CONFIG_NAME)


# ----------------------------------------------------------------------------------------------------------
# The loop.


@dataclass
class TrainResult:
    iterations: int
    env_steps: int
    best_success: float
    best_dir: Path | None
    last_checkpoint: Path | None
    interrupted: bool
    # The metrics rows (of this process's session; rank 0 alone keeps those of an earlier one).
    rows: list[dict[str, Any]]


@dataclass
class ResumePoint:
    """What rank 0 read from the checkpoint a resumed run continues from."""

    checkpoint: Path
    state: dict[str, Any]
    meta: dict[str, Any]


def _seed_everything(seed: int) -> None:
    import random

    import numpy as np

    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


_stats_row = episode_stats_row


class Trainer:
    """Holds the run's state; `run()` executes the iterations. Use `train(cfg)` for the whole thing.

    Started by torchrun or accelerate launch, every process runs this same loop on its share of the envs
    (`Distributed` says which); the update, the episode statistics and the stop decisions are global, and
    only rank 0 touches the run directory, the logs, the Hub and W&B. A learner that runs in one process
    only (td3) refuses such a launch here, before anything is read or written.

    `algorithm` (after `setup`) is the learner; `opt`, `collector`, `buffer`, `new_buffer()` and
    `reward_normalizer` are PPO's, passed through for the experiments that drive them.
    """

    def __init__(
        self,
        cfg: KORRTrainConfig,
        make_policy: PolicyFactory | None = None,
        make_env: EnvFactory | None = None,
        on_iteration_end: Callable[[Trainer, dict[str, Any]], None] | None = None,
        dist: Distributed | None = None,
    ) -> None:
        self.dist = dist or _join(cfg)
        # Compared before `validate` fills in per-process defaults (the time-stamped output_dir).
        self.dist.check_same_config(cfg.to_dict())
        cfg.validate()
        self.algorithm_class = algorithm_class(cfg.algorithm)
        self.algorithm_class.check_launch(self.dist)
        cfg.output_dir = Path(self.dist.broadcast(str(cfg.output_dir), "output_dir"))
        # This rank's envs: columns env_offset ... env_offset + num_envs - 1 of the rollout.
        self.env_offset, self.num_envs = self.dist.env_slice(cfg.num_envs)
        self.num_eval_envs = self.dist.env_slice(cfg.eval.num_envs or cfg.num_envs, "eval.num_envs")[1]
        self.cfg = cfg
        self.make_policy = make_policy or default_make_policy
        self.make_env = make_env or default_make_env
        self.on_iteration_end = on_iteration_end
        self.output_dir = Path(cfg.output_dir)
        self.checkpoints_dir = self.output_dir / CHECKPOINTS_DIR
        self.stop = StopFlag()
        self.iteration = 0
        self.env_steps = 0
        self.best_success = -math.inf
        self.best_iteration: int | None = None
        self._envs: list[Any] = []
        self._run_lock: IO[str] | None = None
        self.algorithm: Algorithm | None = None

    # -- PPO's parts, for the experiments that drive them ----------------------------------------------

    def _learner(self) -> Any:
        if self.algorithm is None:
            raise AttributeError("the learner is built in setup(); call it first")
        return self.algorithm

    @property
    def opt(self) -> Optimizers:
        return self._learner().opt

    @property
    def collector(self) -> RolloutCollector:
        return self._learner().collector

    @property
    def buffer(self) -> RolloutBuffer | None:
        return self._learner().buffer

    @property
    def reward_normalizer(self) -> RewardNormalizer:
        return self._learner().reward_normalizer

    def new_buffer(self) -> RolloutBuffer:
        """An empty rollout buffer shaped for one PPO iteration of this rank's envs (after `setup`)."""
        return self._learner().new_buffer()

    # -- setup --------------------------------------------------------------------------------------------

    def _resume_source(self) -> Path | None:
        if not self.cfg.resume:
            return None
        ckpt = last_checkpoint(self.output_dir)
        if ckpt is None:
            raise CheckpointError(
                f"--resume=true but {self.checkpoints_dir} has no checkpoint (no 'last' link) to resume from"
            )
        saved_cfg_path = ckpt / PRETRAINED_DIR / TRAIN_CONFIG_NAME
        saved = KORRTrainConfig.load(saved_cfg_path)
        moved_base = base_beside_save(ckpt / PRETRAINED_DIR)
        if moved_base is not None:
            # The train config records the base as an absolute path of the machine that wrote it; the policy
            # config beside it records it relative to the save, which still holds when a run and its base
            # move together (a committed run in another clone).
            saved.policy.base_policy_path = moved_base
        changes = resume_config_changes(saved, self.cfg)
        if changes:
            raise ValueError(
                f"Cannot resume from {ckpt}: it was made with another config. Changed: "
                + "; ".join(changes)
                + ". Only these may change when resuming: "
                + ", ".join(RESUMABLE_FIELDS)
                + ". To change the experiment, start a new run in another --output_dir."
            )
        return ckpt

    def _open_run_dir(self) -> ResumePoint | None:
        """Check and lock the run directory and read the checkpoint to resume from (rank 0's job)."""
        self.cfg.check_output_dir()
        check_writable(self.output_dir)
        self._run_lock = lock_run_dir(self.output_dir)
        ckpt = self._resume_source()
        if ckpt is None:
            return None
        state, meta = load_training_state(ckpt / TRAINING_STATE_DIR)
        return ResumePoint(ckpt, state, meta)

    def _release_run_dir(self) -> None:
        if self._run_lock is not None:
            self._run_lock.close()
            self._run_lock = None

    def setup(self) -> None:
        cfg, dist = self.cfg, self.dist
        resume = dist.on_main(self._open_run_dir, "opening the run directory")
        if cfg.torch_num_threads is not None:
            torch.set_num_threads(cfg.torch_num_threads)
        _seed_everything(cfg.seed)
        self.device = dist.device

        # Rank 0 loads a resumed policy (or, starting, the `--policy.path` save); the others build a fresh
        # one and receive its weights below.
        pretrained_dir = resume.checkpoint / PRETRAINED_DIR if resume else cfg.policy.pretrained_path
        with dist.together("building the policy"):
            self.policy = self.make_policy(cfg, dist.main_only(lambda: pretrained_dir))
        self.policy.eval()
        # Refuse before any rollout (and before spawning env workers) when the features disagree.
        from lerobot.envs.utils import env_to_policy_features

        check_features(env_to_policy_features(cfg.env), self.policy)

        # The learner's own draws (PPO's minibatch order, TD3's replay samples): alike on every rank, so the
        # ranks' rows make up the same minibatches. Checkpointed with the RNG states.
        self.generator = torch.Generator().manual_seed(cfg.seed)
        dist.seed_rank(cfg.seed)
        self.algorithm = self.algorithm_class(self)
        self.algorithm.build()
        if resume is not None:
            self._restore(resume)
        # Written after the policy is built: it pins the base's resolved revision into the config.
        dist.on_main(lambda: cfg.save(self.output_dir / TRAIN_CONFIG_NAME), "writing train_config.json")
        self.metrics = dist.main_only(
            lambda: MetricsWriter(self.output_dir, resume_from_iteration=self.iteration if resume else None)
        )
        # A run resumed at iteration 0 (stopped in its first rollout) may have logged its start evaluation.
        self.start_evaluated = dist.broadcast(bool(self.metrics and self.metrics.rows), "metrics")
        use_wandb = cfg.wandb.enable and cfg.wandb.project
        self.wandb = dist.main_only(lambda: WandBRun(cfg)) if use_wandb else None

        with dist.together("building the envs"):
            self.vec_env = self._build_env(cfg.env, self.num_envs, cfg.num_workers)
        self._envs.append(self.vec_env)
        obs = self.algorithm.start(self.vec_env)
        check_env_spaces(self.vec_env, obs, self.policy)
        self._eval_envs: dict[str, tuple[Any, int]] = {}

    def _restore(self, resume: ResumePoint) -> None:
        state, meta = resume.state, resume.meta
        assert self.algorithm is not None
        self.algorithm.load_training_state(state)
        self.iteration = int(meta["iteration"])
        self.env_steps = int(meta["env_steps"])
        self.best_success = -math.inf if meta["best_success"] is None else float(meta["best_success"])
        self.best_iteration = meta.get("best_iteration")
        rank_rng = [state["rng"], *state.get("rank_rng", [])]
        saved_world = int(meta.get("world_size", 1))
        if saved_world == self.dist.world_size:
            set_rng_state(rank_rng[self.dist.rank], self.generator)
        else:
            # Rank 0's state holds the shared minibatch generator; the others start fresh streams.
            set_rng_state(rank_rng[0], self.generator)
            self.dist.seed_rank(self.cfg.seed + self.iteration)
            logger.warning(
                "The checkpoint was written by %d processes, this run has %d: the ranks' random streams "
                "are re-seeded, so the run continues but will not match an uninterrupted one.",
                saved_world,
                self.dist.world_size,
            )
        logger.info(
            "Resuming from %s (iteration %d, %d env steps)", resume.checkpoint, self.iteration, self.env_steps
        )

    def reset_seed(self, iteration: int) -> int:
        """The seed this rank's envs reset with at the start of `iteration` (0-based)."""
        # Env k of the whole run resets with seed + iteration * num_envs + k, whichever rank steps it.
        return self.cfg.seed + iteration * self.cfg.num_envs + self.env_offset

    def close(self) -> None:
        for env in self._envs:
            with contextlib.suppress(Exception):
                env.close()
        self._envs.clear()
        self._release_run_dir()

    def overlaps(self, num_envs: int, num_workers: int) -> bool:
        """Whether an env of this size steps its groups apart: the run's `overlap`, where it can."""
        return bool(self.cfg.overlap) and min(num_envs, num_workers) >= 2

    def _build_env(self, env_cfg: Any, num_envs: int, num_workers: int) -> Any:
        # A factory is asked for overlap only in a run that overlaps, so that one written for the
        # sequential loop (num_envs, num_workers) keeps working.
        if self.overlaps(num_envs, num_workers):
            return self.make_env(env_cfg, num_envs, num_workers, overlap=True)
        return self.make_env(env_cfg, num_envs, num_workers)

    # -- evaluation ---------------------------------------------------------------------------------------

    def _eval_env(self, disturbed: bool) -> tuple[Any, int]:
        cfg = self.cfg
        n = self.num_eval_envs
        key = "disturbed" if disturbed else "clean"
        if key not in self._eval_envs:
            # Evaluations run to the full cap: an env that ends hopeless episodes early is not reused.
            early_failure = bool(getattr(cfg.env, "early_failure", False))
            if not disturbed and n == self.num_envs and not early_failure:
                self._eval_envs[key] = (self.vec_env, n)
            else:
                env_cfg = replace_env(cfg.env, disturbance=disturbed, early_failure=False)
                with self.dist.together("building the evaluation envs"):
                    env = self._build_env(env_cfg, n, min(cfg.num_workers, n))
                self._envs.append(env)
                self._eval_envs[key] = (env, n)
        return self._eval_envs[key]

    def _max_eval_steps(self) -> int:
        episode_length = env_episode_length(self.cfg.env)
        return int(episode_length) + 1 if episode_length else 10 * int(self.cfg.steps_per_iteration)

    def run_evaluation(self) -> dict[str, Any]:
        cfg = self.cfg
        row: dict[str, Any] = {}
        t0 = time.perf_counter()
        # This rank's episodes: seeds eval.seed + first, ..., in a share of the run's n_episodes.
        first, count = self.dist.share(cfg.eval.n_episodes)
        for disturbed in (False, True) if cfg.eval.with_disturbance else (False,):
            env, n = self._eval_env(disturbed)
            prefix = "eval_disturbed" if disturbed else "eval"
            with self.dist.together(prefix):
                local = evaluate(
                    self.policy,
                    env,
                    n,
                    count,
                    cfg.eval.seed + first,
                    self.device,
                    self._max_eval_steps(),
                    # Both kinds of eval env were built for it where it can run (`_build_env`).
                    overlap=self.overlaps(n, cfg.num_workers),
                )
            stats = EpisodeStats.merged(self.dist.gather(local, prefix))
            if env is self.vec_env and self.algorithm is not None:
                self.algorithm.evaluation_used_training_env()
            row.update(_stats_row(prefix, stats))
        row["eval/time_s"] = time.perf_counter() - t0
        key = "eval_disturbed/success_rate" if cfg.eval.select_best_by == "disturbed" else "eval/success_rate"
        if row[key] > self.best_success:
            self.best_success, self.best_iteration = row[key], self.iteration
            self._save_best(row)
        row["eval/best_success_rate"] = self.best_success
        return row

    def _save_best(self, eval_row: dict[str, Any]) -> None:
        info = {"iteration": self.iteration, "env_steps": self.env_steps, **eval_row}

        def write(tmp: Path) -> None:
            save_policy_dir(self.policy, tmp / PRETRAINED_DIR, self.cfg)
            (tmp / "eval_info.json").write_text(json.dumps(info, indent=2))

        self.dist.on_main(lambda: atomic_write_dir(self.output_dir / BEST_DIR, write), "saving best policy")

    # -- checkpoints --------------------------------------------------------------------------------------

    def _snapshot(self) -> dict[str, Any]:
        """This rank's part of the training state: its random streams and the learner's per-rank part
        (PPO: its envs' return trackers)."""
        assert self.algorithm is not None
        return {"rng": rng_state(self.generator), "algorithm": self.algorithm.rank_state()}

    def _training_state(self, snapshots: list[dict[str, Any]]) -> dict[str, Any]:
        """The training state from every rank's snapshot, laid out as one process's (plus `rank_rng`)."""
        assert self.algorithm is not None
        state = {
            **self.algorithm.training_state([s["algorithm"] for s in snapshots]),
            "rng": snapshots[0]["rng"],
        }
        if len(snapshots) > 1:
            state["rank_rng"] = [s["rng"] for s in snapshots[1:]]
        return state

    def save_checkpoint(self, snapshot: dict[str, Any] | None = None, tag: str = "") -> Path:
        """Checkpoint the state after `self.iteration` completed iterations (atomically; `last` moves to it
        unless `tag` marks a diagnostic checkpoint, e.g. after a non-finite loss). Every rank calls it with
        its snapshot; rank 0 writes."""
        name = f"{self.iteration:06d}{tag}"
        state = self._training_state(self.dist.gather(snapshot or self._snapshot(), "checkpoint"))
        best = None if self.best_success == -math.inf else self.best_success
        meta = {
            "iteration": self.iteration,
            "env_steps": self.env_steps,
            "best_success": best,
            "best_iteration": self.best_iteration,
            "world_size": self.dist.world_size,
        }

        def write(tmp: Path) -> None:
            save_policy_dir(self.policy, tmp / PRETRAINED_DIR, self.cfg)
            save_training_state(tmp / TRAINING_STATE_DIR, state, meta)

        def save() -> Path:
            path = atomic_write_dir(self.checkpoints_dir / name, write)
            if not tag:
                update_last_link(self.checkpoints_dir, name)
                prune_checkpoints(self.checkpoints_dir, self.cfg.keep_last_n_checkpoints)
            logger.info("Saved checkpoint %s", path)
            return path

        return self.dist.on_main(save, f"saving checkpoint {name}")

    # -- the loop -----------------------------------------------------------------------------------------

    def run(self) -> TrainResult:
        cfg = self.cfg
        interrupted = False
        with self.stop.installed():
            try:
                self.setup()
            except BaseException:
                self.close()  # a refused or failed setup: its envs and the run directory's lock
                raise
            assert self.algorithm is not None
            progress = tqdm(
                total=cfg.num_iterations * cfg.batch_size,
                initial=self.env_steps,
                unit="step",
                desc=f"korr {cfg.algorithm}",
                dynamic_ncols=True,
                disable=not self.dist.is_main,
            )
            try:
                if cfg.eval.freq and cfg.eval.at_start and self.iteration == 0 and not self.start_evaluated:
                    row = {"iteration": 0, "env_steps": 0, "time_s": 0.0, **self.run_evaluation()}
                    self._log(row)
                t_start = time.perf_counter()
                while self.iteration < cfg.num_iterations:
                    self.dist.context = f"iteration {self.iteration + 1}"
                    snapshot = self._snapshot()
                    point = self.algorithm.begin_iteration()
                    try:
                        row = self._iteration(progress)
                    except RolloutInterrupted:
                        # Save the state the iteration started from (PPO had updated nothing yet; TD3's
                        # interleaved updates are rolled back), so a resume repeats it whole.
                        set_rng_state(snapshot["rng"], self.generator)
                        self.algorithm.rollback(point)
                        self.save_checkpoint(snapshot)
                        interrupted = True
                        break
                    except NonFiniteError as e:
                        path = self.save_checkpoint(tag="-nonfinite")
                        raise NonFiniteError(
                            f"Stopped at iteration {self.iteration + 1}: {e}. State saved to {path}; last "
                            f"regular checkpoint is {last_checkpoint(self.output_dir)}."
                        ) from e
                    row["time_s"] = time.perf_counter() - t_start
                    self._log(row)
                    progress.set_postfix(
                        sps=f"{row['sps']:.0f}",
                        success=f"{row.get('train/success_rate', float('nan')):.2f}",
                        eval=f"{row['eval/success_rate']:.2f}" if "eval/success_rate" in row else "-",
                    )
                    if self.on_iteration_end is not None:
                        self.on_iteration_end(self, row)
                    stop = self.dist.anyone(self.stop.requested, "end of iteration")
                    last = self.iteration == cfg.num_iterations
                    if self.iteration % cfg.save_freq == 0 or last or stop:
                        self.save_checkpoint()
                    if stop:
                        interrupted = True
                        break
            finally:
                progress.close()
                self.close()
                if self.metrics is not None and self.metrics.rows:
                    with contextlib.suppress(Exception):
                        plot_training_curve(
                            self.metrics.rows, self.output_dir / CURVE_PNG, title=str(cfg.job_name)
                        )
                if self.wandb is not None:
                    self.wandb.finish()

        if not interrupted and getattr(cfg.policy, "push_to_hub", False):
            self.dist.main_only(self.push_best_to_hub)
        best_dir = self.output_dir / BEST_DIR
        return TrainResult(
            iterations=self.iteration,
            env_steps=self.env_steps,
            best_success=self.best_success,
            best_dir=best_dir if best_dir.exists() else None,
            last_checkpoint=last_checkpoint(self.output_dir),
            interrupted=interrupted,
            rows=list(self.metrics.rows) if self.metrics is not None else [],
        )

    def stop_requested(self) -> bool:
        """Polled every rollout step: a stop seen by any rank stops all of them at the same step."""
        return self.dist.anyone(self.stop.requested, "rollout step")

    def _iteration(self, progress: tqdm) -> dict[str, Any]:
        cfg = self.cfg
        assert self.algorithm is not None
        learned = self.algorithm.iteration(lambda n: progress.update(n * self.dist.world_size))
        rollout_s, update_s = learned.pop("rollout_s"), learned.pop("update_s")
        self.iteration += 1
        self.env_steps += cfg.batch_size
        row: dict[str, Any] = {
            "iteration": self.iteration,
            "env_steps": self.env_steps,
            "rollout_s": rollout_s,
            "update_s": update_s,
            "rollout_sps": cfg.batch_size / rollout_s,
            "sps": cfg.batch_size / (rollout_s + update_s),
            **learned,
            **resident_memory_mb(),
        }
        is_last = self.iteration == cfg.num_iterations
        if cfg.eval.freq and (self.iteration % cfg.eval.freq == 0 or is_last):
            row.update(self.run_evaluation())
        return row

    def _log(self, row: dict[str, Any]) -> None:
        if self.metrics is not None:
            self.metrics.write(row)
        if self.wandb is not None:
            self.wandb.log(row, step=row["env_steps"])

    # -- hub ----------------------------------------------------------------------------------------------

    def push_best_to_hub(self) -> str:
        """Upload the best refined policy (`best/pretrained_model`) to `policy.repo_id` with a model card of
        its evaluation, as lerobot-train pushes its final model; `lerobot-eval --policy.path=<repo>` loads
        it back (its base is rebuilt from the reference pinned in its config)."""
        folder = self.output_dir / BEST_DIR / PRETRAINED_DIR
        if not folder.exists():
            raise CheckpointError(f"no best policy in {folder} to push (evaluation is off: eval.freq=0)")
        info = json.loads((self.output_dir / BEST_DIR / "eval_info.json").read_text())
        best = self.make_policy(self.cfg, folder)
        success = {"refined (deterministic residual)": info["eval/success_rate"]}
        if info.get("eval_disturbed/success_rate") is not None:
            success["refined, with disturbances"] = info["eval_disturbed/success_rate"]
        card = {
            "env_type": self.cfg.env.type,
            "task": getattr(self.cfg.env, "task", None),
            "success_rates": success,
            "n_episodes": self.cfg.eval.n_episodes,
            "notes": f"Trained with lerobot-korr-train for {self.iteration} iterations ({self.env_steps} env "
            f"steps); best evaluation at iteration {info['iteration']}.",
        }
        repo_id = self.cfg.policy.repo_id
        best.push_to_hub(
            repo_id,
            private=self.cfg.policy.private,
            commit_message=f"Upload refined korr policy (eval success {info['eval/success_rate']:.3f})",
            card_kwargs=card,
        )
        logger.info("Model pushed to %s", repo_id)
        return repo_id


def train(
    cfg: KORRTrainConfig,
    make_policy: PolicyFactory | None = None,
    make_env: EnvFactory | None = None,
    on_iteration_end: Callable[[Trainer, dict[str, Any]], None] | None = None,
) -> TrainResult:
    """Run (or resume) a whole training run, in this process or (under a launcher) as one of its ranks."""
    dist = _join(cfg)
    try:
        return Trainer(cfg, make_policy, make_env, on_iteration_end, dist=dist).run()
    finally:
        dist.close()


def _join(cfg: KORRTrainConfig) -> Distributed:
    device = getattr(cfg.policy, "device", None) or "cpu"
    return Distributed.from_environment(device, cfg.distributed_timeout_s)
