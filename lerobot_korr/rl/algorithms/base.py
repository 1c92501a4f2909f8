"""What a learner is to the training loop.

The `Trainer` (`lerobot_korr.rl.trainer`) keeps the services every learner uses: setup (run directory,
lock, resume, seeds, the policy, the envs), training-time evaluation and the best policy, atomic
checkpoints, metrics (JSONL, CSV, W&B, the training curve), the progress bar, Ctrl-C/SIGTERM and the
processes of a distributed run. An `Algorithm` is built once from `cfg.algorithm` and owns the rest: its
optimizers and networks beyond the policy, how it collects experience and how it learns from it, and its
part of the training state. Modeled on LeRobot 0.6.1's `lerobot.rl.algorithms.RLAlgorithm` (update and
state owned by the algorithm, `state_dict` / `load_state_dict` for checkpoints); that class drives an
actor/learner pair over gRPC with a batch iterator, where our learners also drive the vector env.

The call order:

    build()                               after the policy is built, before a resume's state is loaded
    load_training_state(state)            when resuming
    start(vec_env) -> first observation   the training env, reset for the first iteration
    per iteration:
        point = begin_iteration()         a rollback point
        iteration(on_step) -> row         collect and learn one iteration; RolloutInterrupted on a stop
        rollback(point)                   (only after RolloutInterrupted: undo the partial iteration)
    rank_state() / training_state(rank_states)   at checkpoints
    evaluation_used_training_env()        an evaluation stepped the training env: reset before collecting
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any, ClassVar

from lerobot_korr.rl.rollout import EpisodeStats

if TYPE_CHECKING:
    from lerobot_korr.rl.distributed import Distributed
    from lerobot_korr.rl.trainer import Trainer


def episode_stats_row(prefix: str, stats: EpisodeStats) -> dict[str, Any]:
    """The metrics of a set of finished episodes under `prefix` ("train", "eval", ...)."""
    return {
        f"{prefix}/episodes": stats.count,
        f"{prefix}/success_rate": stats.success_rate,
        f"{prefix}/return": stats.mean_return,
        f"{prefix}/episode_length": stats.mean_length,
    }


class Algorithm(abc.ABC):
    """One learner of the `korr` residual (see the module docstring for the call order)."""

    name: ClassVar[str] = ""

    def __init__(self, trainer: Trainer) -> None:
        self.trainer = trainer
        self.cfg = trainer.cfg
        self.policy = trainer.policy
        self.dist = trainer.dist
        self.device = trainer.device

    @classmethod
    def check_launch(cls, dist: Distributed) -> None:
        """Refuse a launch this learner does not support (before anything is built or written); every
        learner runs in one process, so the default accepts any."""
        del dist

    @abc.abstractmethod
    def build(self) -> None:
        """Optimizers and the learner's own networks and buffers, around `self.policy`."""

    @abc.abstractmethod
    def start(self, vec_env: Any) -> Mapping[str, Any]:
        """Take the training vector env and reset it for the first iteration; its first observation."""

    @abc.abstractmethod
    def iteration(self, on_step: Callable[[int], None]) -> dict[str, Any]:
        """Collect and learn iteration `trainer.iteration` (0-based); `on_step(n)` after each vector-env
        step of n envs. Its metrics row, with `rollout_s` and `update_s`; the trainer adds the counters,
        rates, memory and evaluation. Raises `RolloutInterrupted` when `trainer.stop_requested()`."""

    def rank_state(self) -> dict[str, Any]:
        """This process's own part of the training state (a copy), gathered from every rank at a
        checkpoint; empty when the state is the same on every rank."""
        return {}

    @abc.abstractmethod
    def training_state(self, rank_states: list[dict[str, Any]]) -> dict[str, Any]:
        """The learner's part of `training_state.pt` (tensors and plain values: a `weights_only` load
        reads it), from the current state and every rank's `rank_state`."""

    @abc.abstractmethod
    def load_training_state(self, state: dict[str, Any]) -> None:
        """Restore what `training_state` wrote (this rank's part of any per-rank entries)."""

    def begin_iteration(self) -> Any:
        """A point `rollback` can return to, taken before each iteration."""
        return self.rank_state()

    @abc.abstractmethod
    def rollback(self, point: Any) -> None:
        """Undo an iteration interrupted by a stop, back to `point` (the trainer restores the RNG)."""

    @abc.abstractmethod
    def evaluation_used_training_env(self) -> None:
        """An evaluation ran on the training vector env: reset it before the next collection."""
