"""PPO (Algorithm 1 of the KORR paper, ResiP's settings): one iteration is a rollout of
`steps_per_iteration` steps of every env into the on-policy buffer, GAE, then `update.ppo_update` (PPO and
the dynamics loss on the same minibatches). Its training state: the two optimizers and the reward
normalizer (per-env returns of every rank, in env order)."""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import Any

import torch

from lerobot_korr.rl.algorithms.base import Algorithm, episode_stats_row
from lerobot_korr.rl.buffer import RolloutBuffer
from lerobot_korr.rl.features import base_features, feature_shape
from lerobot_korr.rl.normalize import RewardNormalizer
from lerobot_korr.rl.rollout import EpisodeStats, RolloutCollector, observation_to_batch
from lerobot_korr.rl.update import make_optimizers, ppo_update, set_learning_rates


class PPOAlgorithm(Algorithm):
    """`opt` (actor+dynamics and critic AdamW), `reward_normalizer`, `collector` (the rollouts) and
    `buffer` (one iteration's transitions) are public: experiments drive them one at a time."""

    name = "ppo"

    def build(self) -> None:
        cfg, dist, trainer = self.cfg, self.dist, self.trainer
        self.opt = make_optimizers(self.policy, cfg)
        dist.broadcast_parameters([*self.opt.actor_params, *self.opt.critic_params])
        self.reward_normalizer = RewardNormalizer(
            trainer.num_envs,
            cfg.ppo.gamma,
            cfg.ppo.reward_clip,
            enabled=cfg.ppo.normalize_reward,
            sum_over_ranks=lambda m: dist.sum_small(m, "reward normalization"),
        )
        self.collector: RolloutCollector | None = None
        self.buffer: RolloutBuffer | None = None

    def start(self, vec_env: Any) -> Mapping[str, Any]:
        cfg, trainer = self.cfg, self.trainer
        self.collector = RolloutCollector(
            vec_env,
            self.policy,
            trainer.num_envs,
            self.device,
            cfg.ppo.gamma,
            cfg.ppo.gae_lambda,
            self.reward_normalizer,
            truncation_as_done=cfg.ppo.truncation_as_done,
            overlap=trainer.overlaps(trainer.num_envs, cfg.num_workers),
        )
        obs = self.collector.reset(seed=trainer.reset_seed(0))
        self.buffer = self.new_buffer()
        return obs

    def new_buffer(self) -> RolloutBuffer:
        """An empty rollout buffer shaped for one iteration of this rank's envs (after `start`)."""
        trainer = self.trainer
        state_dim, action_dim = self._dims()
        return RolloutBuffer(
            self.cfg.steps_per_iteration,
            trainer.num_envs,
            state_dim,
            action_dim,
            device=self.device,
            env_offset=trainer.env_offset,
            total_envs=self.cfg.num_envs,
        )

    def _dims(self) -> tuple[int, int]:
        # From the state mapping and the base's action feature, not from a base inference: that would draw
        # diffusion noise from the RNG just restored on resume.
        assert self.collector is not None, "call start() first"
        with torch.no_grad():
            x = self.policy.state_vector(observation_to_batch(self.collector.obs, self.device))
        action_dim = feature_shape(base_features(self.policy)[1]["action"])[-1]
        return int(x.shape[-1]), int(action_dim)

    def iteration(self, on_step: Callable[[int], None]) -> dict[str, Any]:
        cfg, dist, trainer = self.cfg, self.dist, self.trainer
        assert self.collector is not None and self.buffer is not None, "call start() first"
        lr_actor, lr_critic = set_learning_rates(self.opt, cfg, trainer.iteration)

        # Rollout: the frozen base proposes, the residual corrects, every env every step.
        if cfg.reset_envs_each_iteration or self.collector.needs_reset:
            self.collector.reset(seed=trainer.reset_seed(trainer.iteration))
        t0 = time.perf_counter()
        with dist.together("rollout"):
            stats = self.collector.collect(self.buffer, should_stop=trainer.stop_requested, on_step=on_step)
        stats = EpisodeStats.merged(dist.gather(stats, "episode statistics"))
        rollout_s = time.perf_counter() - t0

        # Update: PPO + dynamics loss on the same minibatches.
        t1 = time.perf_counter()
        train_actor = trainer.iteration >= cfg.ppo.critic_only_iterations
        update = ppo_update(
            self.policy, self.buffer, self.opt, cfg, trainer.generator, train_actor=train_actor, dist=dist
        )
        update_s = time.perf_counter() - t1
        return {
            "rollout_s": rollout_s,
            "update_s": update_s,
            "lr/actor": lr_actor if train_actor else 0.0,
            "lr/critic": lr_critic,
            **episode_stats_row("train", stats),
            **update,
        }

    def rank_state(self) -> dict[str, Any]:
        return {"reward_normalizer": self.reward_normalizer.state_dict()}

    def training_state(self, rank_states: list[dict[str, Any]]) -> dict[str, Any]:
        # The normalizer's per-env returns of every rank in env order: the layout of one process.
        normalizer = dict(rank_states[0]["reward_normalizer"])
        normalizer["returns"] = torch.cat([s["reward_normalizer"]["returns"] for s in rank_states])
        return {
            "actor_optimizer": self.opt.actor.state_dict(),
            "critic_optimizer": self.opt.critic.state_dict(),
            "reward_normalizer": normalizer,
        }

    def load_training_state(self, state: dict[str, Any]) -> None:
        trainer = self.trainer
        self.opt.actor.load_state_dict(state["actor_optimizer"])
        self.opt.critic.load_state_dict(state["critic_optimizer"])
        normalizer = dict(state["reward_normalizer"])
        normalizer["returns"] = normalizer["returns"][
            trainer.env_offset : trainer.env_offset + trainer.num_envs
        ]
        self.reward_normalizer.load_state_dict(normalizer)

    def rollback(self, point: Any) -> None:
        # Nothing was updated before the rollout ended: only the normalizer's running returns moved.
        self.reward_normalizer.load_state_dict(point["reward_normalizer"])

    def evaluation_used_training_env(self) -> None:
        if self.collector is not None:
            self.collector.needs_reset = True
