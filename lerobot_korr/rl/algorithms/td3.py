"""TD3 on the `korr` residual (ResFiT's residual TD3, Ankile et al. 2025), with demonstrations in its replay.

The actor is the policy's own residual under `residual_squash="tanh"`: at (x, a_base) it executes
a_exe = a_base + action_scale * tanh(mu(actor_input(x, a_base))), where the actor input is the policy's
(the imagined Koopman latent z' = A g(x) + B a_base, or [x, a_base] for ResiP's `none`). The base's action
goes to the actor and to the critics Q_k(x, a_base, a_exe). The learner's own state, in the checkpoint's
training state and never in the policy's save: the Q ensemble and its target, the target actor (a copy of
the residual, dynamics included), the three optimizers, the counters and, unless
`td3.checkpoint_replay=false`, the online replay and the demo replay.

One iteration is `steps_per_iteration` vector-env steps; after each step, `td3.utd_ratio * num_envs`
updates (the fraction carried over), each on a batch mixed from the online replay and the demos by
LeRobot's `OnlineOfflineMixer`:

1. critic: y = R_n + gamma^m (1 - terminal) min over `target_min_critics` random target heads of
   Q_target(x', a_base', a_base' + action_scale * tanh(mu_target(x', a_base')) + clipped noise), with R_n
   and m from the n-step window (`replay.nstep_returns`); the loss is the mean over heads of the squared
   TD error; then a soft update of the target critics;
2. every `actor_update_interval`-th update after `critic_warmup_updates`: the actor ascends the mean over
   heads of Q(x, a_base, a_base + action_scale * tanh(mu(x, a_base))) (less `bc_weight` times the squared
   distance of that action from the demonstrated one on the batch's demo rows, TD3+BC), then a soft update
   of the target actor;
3. every update: the dynamics loss on (x, a_exe, x_next) of the batch (demo rows included), masked where
   x_next is not the state that followed, stepped with the dynamics' own optimizer (with the actor's
   gradient too on actor updates, unless `policy.detach_dynamics_from_rl`).

Collection executes the deterministic refined action plus exploration noise (uniform `warmup_noise` before
`learning_starts`, then Gaussian of the scheduled std, per step or held over the base's chunk as
`policy.exploration_noise` says). It runs in one process: under torchrun it is refused at start.
"""

from __future__ import annotations

import copy
import logging
import math
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch
from lerobot.rl.data_sources import OnlineOfflineMixer
from torch import Tensor, nn

from lerobot_korr.rl.algorithms.base import Algorithm, episode_stats_row
from lerobot_korr.rl.critics import QEnsemble, soft_update
from lerobot_korr.rl.demos import load_demo_replay
from lerobot_korr.rl.distributed import Distributed
from lerobot_korr.rl.replay import TransitionReplay
from lerobot_korr.rl.rollout import (
    EpisodeCounters,
    EpisodeStats,
    NonFiniteError,
    RolloutInterrupted,
    check_finite_observation,
    observation_to_batch,
    policy_inputs,
)
from lerobot_korr.rl.update import dynamics_relative_error_of

logger = logging.getLogger(__name__)


def _rows(obs: Mapping[str, Any], rows: np.ndarray) -> dict[str, np.ndarray]:
    return {k: np.asarray(v)[rows] for k, v in obs.items() if isinstance(v, np.ndarray)}


class OffPolicyCollector:
    """Steps the training vector env one vector step at a time and writes each transition to the replay
    as soon as its successor is known: the next step's (x, a_base), or for an episode's last step the
    state of its final observation (and, to bootstrap a truncation, a fresh base chunk's first action
    there). Keeps the current observation, the pending row and the per-env episode counters."""

    def __init__(
        self,
        vec_env: Any,
        policy: Any,
        replay: TransitionReplay,
        num_envs: int,
        device: torch.device | str,
        truncation_as_done: bool,
    ) -> None:
        self.vec_env, self.policy, self.replay, self.num_envs = vec_env, policy, replay, num_envs
        self.device, self.truncation_as_done = device, truncation_as_done
        self.obs: Mapping[str, Any] | None = None
        self.needs_reset = True
        # (x, a_base) of `obs`, computed at the end of the last iteration: the next step reuses them
        # instead of advancing the base's queues twice on one observation.
        self._pending: tuple[Tensor, Tensor] | None = None
        # The last step's transition, waiting for its successor.
        self._open: dict[str, Tensor] | None = None
        self._episodes = EpisodeCounters(num_envs)

    def reset(self, seed: int | None) -> Mapping[str, Any]:
        if self._open is not None:
            raise RuntimeError("reset with a transition still open: call finish() first")
        # The replay's newest transitions are the last of their episodes now.
        self.replay.mark_cut()
        self.obs, _ = self.vec_env.reset(seed=seed)
        self.policy.reset()
        self._pending = None
        self._episodes.reset()
        self.needs_reset = False
        return self.obs

    def _inputs(self, where: str) -> tuple[Tensor, Tensor]:
        batch = observation_to_batch(self.obs, self.device)
        check_finite_observation(batch, where)
        inputs, self._pending = self._pending, None
        return policy_inputs(self.policy, batch) if inputs is None else inputs

    def _close(self, x: Tensor, a_base: Tensor) -> None:
        if self._open is None:
            return
        row, self._open = self._open, None
        known = row.pop("known")
        row["x_next"] = torch.where(known[:, None], row["x_next"], x)
        row["a_base_next"] = torch.where(known[:, None], row["a_base_next"], a_base)
        self.replay.add(**{k: v.detach().cpu() for k, v in row.items()})

    @torch.no_grad()
    def step(self, noise: Callable[[Tensor], Tensor], t: int) -> tuple[EpisodeStats, float]:
        """One vector-env step: the deterministic refined action plus `noise(a_base)`. Returns the episodes
        that ended and the mean |a_exe - a_base| of the deterministic action (the residual's size)."""
        if self.obs is None or self.needs_reset:
            raise RuntimeError("call reset() before step()")
        policy = self.policy
        x, a_base = self._inputs(f"rollout step {t}")
        self._close(x, a_base)
        deterministic = policy.executed_action(a_base, policy.residual_mean(x, a_base))
        a_exe = deterministic + noise(a_base)
        env_action = policy.unnormalize_action(a_exe).detach().cpu().numpy().astype(np.float32)
        # The env workers ignore SIGINT, so a Ctrl-C never fails this step: the trainer polls for it.
        next_obs, reward, terminated, truncated, info = self.vec_env.step(env_action)
        terminated = np.asarray(terminated, dtype=bool)
        truncated = np.asarray(truncated, dtype=bool)
        done = terminated | truncated
        raw_reward = np.asarray(reward, dtype=np.float64)
        success = np.asarray(info.get("is_success", np.zeros(self.num_envs, dtype=bool)), dtype=bool)

        x_next, a_base_next = torch.zeros_like(x), torch.zeros_like(a_base)
        done_rows = np.nonzero(done)[0]
        if done_rows.size:
            # The env has already reset these rows: their successor is the episode's final observation.
            final = observation_to_batch(_rows(info["final_obs"], done_rows), self.device)
            check_finite_observation(final, f"final observation at rollout step {t}")
            rows_t = torch.from_numpy(done_rows).to(x.device)
            x_next[rows_t] = policy.state_vector(final)
            bootstrap = truncated[done_rows] & ~terminated[done_rows] & (not self.truncation_as_done)
            if bootstrap.any():
                # The rollout never asks the base at a final observation: take the first action of a fresh
                # chunk there (the base would start one there after a reset with that history).
                which = np.nonzero(bootstrap)[0]
                final_boot = {k: v[torch.from_numpy(which).to(v.device)] for k, v in final.items()}
                a_base_next[rows_t[torch.from_numpy(which).to(x.device)]] = policy.fresh_inputs(final_boot)[1]
        terminal = terminated | (truncated & self.truncation_as_done)
        self._open = {
            "x": x,
            "a_base": a_base,
            "a_exe": a_exe,
            "reward": torch.from_numpy(raw_reward).float(),
            "x_next": x_next,
            "a_base_next": a_base_next,
            "terminal": torch.from_numpy(terminal),
            "ended": torch.from_numpy(done),
            "known": torch.from_numpy(done).to(x.device),
        }

        stats = EpisodeStats()
        self._episodes.step(raw_reward, success, done, stats)
        if done_rows.size:
            policy.reset(env_ids=done_rows.tolist())
        self.obs = next_obs
        return stats, float((deterministic - a_base).abs().mean())

    @torch.no_grad()
    def finish(self) -> None:
        """Close the open transition with the current observation's inputs (kept for the next step)."""
        x, a_base = self._inputs("end of iteration")
        self._close(x, a_base)
        self._pending = (x, a_base)


class TD3Algorithm(Algorithm):
    """See the module docstring. `critic`, `critic_target`, `actor_target`, `replay`, `demos` and the
    counters `updates` / `actor_updates` are public for inspection."""

    name = "td3"

    @classmethod
    def check_launch(cls, dist: Distributed) -> None:
        if dist.world_size > 1:
            raise ValueError(
                f"--algorithm=td3 runs in one process, but this launch has {dist.world_size} (torchrun or "
                "accelerate launch): its replay and interleaved updates are not split over processes. "
                "Start lerobot-korr-train without the launcher (more envs: --num_envs, --num_workers), "
                "or use --algorithm=ppo, which runs distributed."
            )

    def build(self) -> None:
        td3, policy = self.cfg.td3, self.policy
        self.state_dim, self.action_dim = int(policy.state_dim), int(policy.action_dim)
        reads_base = td3.critic_input == "state_base_action"
        self.critic = QEnsemble(
            self.state_dim + (2 if reads_base else 1) * self.action_dim,
            td3.critic_hidden_size,
            td3.critic_num_layers,
            td3.num_critics,
            td3.critic_layer_norm,
        ).to(self.device)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        # The target actor: the whole residual (actor MLP and the dynamics its input comes from).
        self.actor_target = copy.deepcopy(policy.residual).requires_grad_(False)
        self.actor_params = [p for p in policy.actor_mean.parameters() if p.requires_grad]
        actor_ids = {id(p) for p in self.actor_params}
        self.dynamics_params = [
            p for p in policy.dynamics_parameters() if p.requires_grad and id(p) not in actor_ids
        ]
        adamw = dict(weight_decay=td3.weight_decay)
        self.critic_opt = torch.optim.AdamW(self.critic.parameters(), lr=td3.lr_critic, **adamw)
        self.actor_opt = torch.optim.AdamW(self.actor_params, lr=td3.lr_actor, **adamw)
        self.dynamics_opt = (
            torch.optim.AdamW(self.dynamics_params, lr=td3.lr_dynamics, **adamw)
            if self.dynamics_params
            else None
        )
        self.replay = TransitionReplay(
            td3.replay_capacity // self.trainer.num_envs,
            self.trainer.num_envs,
            self.state_dim,
            self.action_dim,
            td3.n_step,
            td3.gamma,
            generator=self.trainer.generator,
            device=self.device,
        )
        self.demos: TransitionReplay | None = None
        self.updates = 0
        self.actor_updates = 0
        # Updates owed to the data collected (`utd_ratio` per transition), the fraction carried over.
        self.update_credit = 0.0
        # Online transitions the replay must hold before an update: 1, or after a resume from a checkpoint
        # without the replay (`td3.checkpoint_replay=false`) `learning_starts` again, so that the first
        # updates do not fit the few transitions collected since.
        self.min_online = 1
        self.collector: OffPolicyCollector | None = None

    def start(self, vec_env: Any) -> Mapping[str, Any]:
        cfg, td3, trainer = self.cfg, self.cfg.td3, self.trainer
        if self.demos is None and td3.demo_datasets:
            self.demos = load_demo_replay(
                self.policy,
                td3.demo_datasets,
                td3.demo_episodes,
                td3.n_step,
                td3.gamma,
                td3.truncation_as_done,
                seed=cfg.seed,
                generator=trainer.generator,
                cache_dir=td3.demo_relabel_cache,
                reward_shaping=getattr(cfg.env, "reward_shaping", 0.0),
            )
        self.mixer = OnlineOfflineMixer(
            self.replay,  # type: ignore[arg-type]  (duck-typed: `sample(batch_size) -> BatchTransition`)
            self.demos,  # type: ignore[arg-type]
            online_ratio=td3.online_ratio if self.demos is not None else 1.0,
        )
        self.collector = OffPolicyCollector(
            vec_env, self.policy, self.replay, trainer.num_envs, self.device, td3.truncation_as_done
        )
        return self.collector.reset(seed=trainer.reset_seed(0))

    # -- collection ---------------------------------------------------------------------------------------

    def _noise(self, a_base: Tensor, env_steps: int) -> Tensor:
        td3 = self.cfg.td3
        mask = self.policy.residual.action_mask
        if env_steps < td3.learning_starts:
            return (torch.rand_like(a_base) * 2 - 1) * td3.warmup_noise * mask
        return td3.exploration_std(env_steps) * self.policy.exploration_noise(a_base) * mask

    def iteration(self, on_step: Callable[[int], None]) -> dict[str, Any]:
        cfg, td3, trainer = self.cfg, self.cfg.td3, self.trainer
        assert self.collector is not None, "call start() first"
        if cfg.reset_envs_each_iteration or self.collector.needs_reset:
            self.collector.reset(seed=trainer.reset_seed(trainer.iteration))
        n = trainer.num_envs
        env_steps = trainer.env_steps
        stats = EpisodeStats()
        sums: dict[str, float] = {}
        counts: dict[str, int] = {}
        residual_sizes = []
        updates_before, actor_updates_before = self.updates, self.actor_updates
        update_s = 0.0
        t0 = time.perf_counter()
        for t in range(cfg.steps_per_iteration):
            if trainer.stop_requested():
                raise RolloutInterrupted(f"stop requested at step {t} of the iteration")
            step_stats, residual_size = self.collector.step(lambda a, s=env_steps: self._noise(a, s), t)
            stats.returns += step_stats.returns
            stats.lengths += step_stats.lengths
            stats.successes += step_stats.successes
            residual_sizes.append(residual_size)
            env_steps += n
            on_step(n)
            if env_steps < td3.learning_starts or len(self.replay) < self.min_online:
                continue
            self.update_credit += td3.utd_ratio * n
            due = int(self.update_credit)
            self.update_credit -= due
            t1 = time.perf_counter()
            for _ in range(due):
                for key, value in self._update(env_steps).items():
                    if value is not None:
                        sums[key] = sums.get(key, 0.0) + value
                        counts[key] = counts.get(key, 0) + 1
            update_s += time.perf_counter() - t1
        self.collector.finish()
        rollout_s = time.perf_counter() - t0 - update_s

        means = {k: sums[k] / counts[k] for k in sums}
        actor_moved = self.actor_updates > actor_updates_before
        row: dict[str, Any] = {
            "rollout_s": rollout_s,
            "update_s": update_s,
            "lr/actor": td3.lr_actor if actor_moved else 0.0,
            "lr/critic": td3.lr_critic if self.updates > updates_before else 0.0,
            **episode_stats_row("train", stats),
            # The CSV's loss columns: the critics' TD loss as the value loss, -Q as the policy loss.
            "loss/value": means.get("critic_loss", math.nan),
            "loss/policy": means.get("actor_loss", math.nan),
            "loss/dynamics": means.get("dynamics_loss", math.nan),
            "q/mean": means.get("q", math.nan),
            "q/target": means.get("target", math.nan),
            "grad_norm/critic": means.get("grad_critic", math.nan),
            "grad_norm/actor": means.get("grad_actor", math.nan),
            "grad_norm/dynamics": means.get("grad_dynamics", math.nan),
            "td3/updates": self.updates,
            "td3/actor_updates": self.actor_updates,
            "td3/updates_this_iteration": self.updates - updates_before,
            "td3/exploration_std": td3.exploration_std(env_steps)
            if env_steps >= td3.learning_starts
            else 0.0,
            "td3/residual_abs": float(np.mean(residual_sizes)) if residual_sizes else math.nan,
            "td3/residual_l2": means.get("residual_l2", math.nan),
            "td3/bc_loss": means.get("bc_loss", math.nan),
            "replay/online": len(self.replay),
            "replay/demos": len(self.demos) if self.demos is not None else 0,
        }
        dynamics = getattr(self.policy, "dynamics", None)
        operator = getattr(dynamics, "operator", None)
        if operator is not None:
            row["dynamics/spectral_radius_a"] = operator.spectral_radius()
        if self.dynamics_params:
            recent = self.replay.newest(cfg.steps_per_iteration)
            row["dynamics/relative_error"] = dynamics_relative_error_of(
                self.policy, recent["x"], recent["a_exe"], recent["x_next"], recent["dynamics_mask"]
            )
        return row

    # -- the update ---------------------------------------------------------------------------------------

    def _critic_input(self, x: Tensor, a_base: Tensor, a_exe: Tensor) -> Tensor:
        if self.cfg.td3.critic_input == "state":
            return torch.cat([x, a_exe], dim=-1)
        return torch.cat([x, a_base, a_exe], dim=-1)

    def _update(self, env_steps: int) -> dict[str, float | None]:
        """One critic update, and the actor's when due, and the dynamics'; their losses."""
        td3, policy = self.cfg.td3, self.policy
        batch = self.mixer.sample(td3.batch_size)
        x, a_base = batch["state"]["x"], batch["state"]["a_base"]
        a_exe, reward = batch["action"], batch["reward"]
        info = batch["complementary_info"]
        assert info is not None
        x_boot, a_base_boot = batch["next_state"]["x"], batch["next_state"]["a_base"]
        mask = policy.residual.action_mask
        std = td3.exploration_std(env_steps)

        with torch.no_grad():
            target_action = self.actor_target.executed_action(
                a_base_boot, self.actor_target.residual_mean(x_boot, a_base_boot)
            )
            if td3.target_policy_noise and std > 0:
                smoothing = (torch.randn_like(target_action) * std).clamp(
                    -td3.target_noise_clip, td3.target_noise_clip
                )
                target_action = target_action + smoothing * mask
            heads = torch.randperm(td3.num_critics, generator=self.trainer.generator)[
                : td3.target_min_critics
            ]
            q_next = self.critic_target(self._critic_input(x_boot, a_base_boot, target_action))
            q_next = q_next[heads.to(q_next.device)].min(dim=0).values
            target = reward + info["discount"] * q_next
        q = self.critic(self._critic_input(x, a_base, a_exe))
        critic_loss = (q - target).pow(2).mean()
        if not bool(torch.isfinite(critic_loss)):
            raise NonFiniteError(f"non-finite critic loss in update {self.updates + 1}")
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        grad_critic = nn.utils.clip_grad_norm_(self.critic.parameters(), td3.max_grad_norm)
        self.critic_opt.step()
        soft_update(self.critic_target, self.critic, td3.tau)

        actor_due = (
            self.updates >= td3.critic_warmup_updates
            and self.updates % td3.actor_update_interval == td3.actor_update_interval - 1
        )
        train_dynamics = bool(self.dynamics_params) and td3.dynamics_coef > 0
        losses: dict[str, float | None] = {
            "critic_loss": float(critic_loss.detach()),
            "q": float(q.detach().mean()),
            "target": float(target.mean()),
            "grad_critic": float(grad_critic),
        }
        loss: Tensor | None = None
        if actor_due:
            # The critics are not stepped here: no gradients for them.
            self.critic.requires_grad_(False)
            try:
                acted = policy.executed_action(a_base, policy.residual_mean(x, a_base))
                actor_loss = -self.critic(self._critic_input(x, a_base, acted)).mean()
            finally:
                self.critic.requires_grad_(True)
            loss = actor_loss
            losses["actor_loss"] = float(actor_loss.detach())
            demo = info["demo"] > 0 if td3.bc_weight > 0 else None
            if demo is not None and bool(demo.any()):
                bc = ((acted[demo] - a_exe[demo]) * mask).pow(2).sum(-1).mean()
                loss = loss + td3.bc_weight * bc
                losses["bc_loss"] = float(bc.detach())
            if td3.residual_l2_weight > 0:
                # The residual as executed (the base's action subtracted); the mean is masked already.
                residual_l2 = (acted - a_base).pow(2).sum(-1).mean()
                loss = loss + td3.residual_l2_weight * residual_l2
                losses["residual_l2"] = float(residual_l2.detach())
        if train_dynamics:
            dynamics_loss = policy.dynamics_loss(x, a_exe, info["x_next"], mask=info["dynamics_mask"])
            loss = (
                td3.dynamics_coef * dynamics_loss
                if loss is None
                else loss + td3.dynamics_coef * dynamics_loss
            )
            losses["dynamics_loss"] = float(dynamics_loss.detach())
        if loss is not None:
            if not bool(torch.isfinite(loss)):
                parts = {k: losses.get(k) for k in ("actor_loss", "dynamics_loss")}
                raise NonFiniteError(f"non-finite loss in update {self.updates + 1}: {parts}")
            self.actor_opt.zero_grad(set_to_none=True)
            if self.dynamics_opt is not None:
                self.dynamics_opt.zero_grad(set_to_none=True)
            loss.backward()
            if actor_due:
                losses["grad_actor"] = float(nn.utils.clip_grad_norm_(self.actor_params, td3.max_grad_norm))
                self.actor_opt.step()
            if self.dynamics_opt is not None:
                losses["grad_dynamics"] = float(
                    nn.utils.clip_grad_norm_(self.dynamics_params, td3.max_grad_norm)
                )
                self.dynamics_opt.step()
            if actor_due:
                soft_update(self.actor_target, policy.residual, td3.tau)
                self.actor_updates += 1
        self.updates += 1
        return losses

    # -- state --------------------------------------------------------------------------------------------

    def _modules(self) -> dict[str, nn.Module]:
        return {
            "critic": self.critic,
            "critic_target": self.critic_target,
            "actor_target": self.actor_target,
            "residual": self.policy.residual,
        }

    def _optimizers(self) -> dict[str, torch.optim.Optimizer]:
        optimizers = {"critic": self.critic_opt, "actor": self.actor_opt}
        if self.dynamics_opt is not None:
            optimizers["dynamics"] = self.dynamics_opt
        return optimizers

    def _counters(self) -> dict[str, Any]:
        return {
            "updates": self.updates,
            "actor_updates": self.actor_updates,
            "update_credit": self.update_credit,
            "min_online": self.min_online,
        }

    def _set_counters(self, counters: dict[str, Any]) -> None:
        self.updates = int(counters["updates"])
        self.actor_updates = int(counters["actor_updates"])
        self.update_credit = float(counters["update_credit"])
        self.min_online = int(counters.get("min_online", 1))

    def training_state(self, rank_states: list[dict[str, Any]]) -> dict[str, Any]:
        # The policy's residual is in the save's model.safetensors; everything else the learner owns is here.
        state = {
            "td3_critic": self.critic.state_dict(),
            "td3_critic_target": self.critic_target.state_dict(),
            "td3_actor_target": self.actor_target.state_dict(),
            "td3_optimizers": {name: opt.state_dict() for name, opt in self._optimizers().items()},
            "td3_counters": self._counters(),
        }
        if self.cfg.td3.checkpoint_replay:
            state["replay"] = self.replay.state_dict()
            # The demos as relabelled at the run's start, so a resume neither re-runs the base over them
            # nor depends on the dataset being where it was.
            state["demos"] = self.demos.state_dict() if self.demos is not None else {}
        return state

    def load_training_state(self, state: dict[str, Any]) -> None:
        self.critic.load_state_dict(state["td3_critic"])
        self.critic_target.load_state_dict(state["td3_critic_target"])
        self.actor_target.load_state_dict(state["td3_actor_target"])
        saved = state["td3_optimizers"]
        for name, opt in self._optimizers().items():
            opt.load_state_dict(saved[name])
        self._set_counters(state["td3_counters"])
        if "replay" not in state:
            # Saved with `td3.checkpoint_replay=false`: the demos are read again by `start`, the online
            # replay is refilled before the next update.
            capacity = self.replay.capacity_rows * self.trainer.num_envs
            self.min_online = max(1, min(self.cfg.td3.learning_starts, capacity))
            logger.warning(
                "The checkpoint holds no replay (td3.checkpoint_replay=false): the demos are relabelled "
                "again and the online replay refilled with the current policy; updates resume once it "
                "holds %d transitions.",
                self.min_online,
            )
            return
        self.replay.load_state_dict(state["replay"])
        demos = state.get("demos") or {}
        if demos:
            self.demos = TransitionReplay(
                int(demos["capacity_rows"]),
                1,
                self.state_dim,
                self.action_dim,
                self.cfg.td3.n_step,
                self.cfg.td3.gamma,
                generator=self.trainer.generator,
                device=self.device,
                demo=True,
            )
            self.demos.load_state_dict(demos)

    def begin_iteration(self) -> dict[str, Any]:
        # Updates run during the iteration: a stop must return to the state the iteration started from.
        return {
            "modules": {name: copy.deepcopy(m.state_dict()) for name, m in self._modules().items()},
            "optimizers": {name: copy.deepcopy(o.state_dict()) for name, o in self._optimizers().items()},
            "counters": self._counters(),
            "replay": self.replay.mark(self.cfg.steps_per_iteration),
        }

    def rollback(self, point: Any) -> None:
        for name, module in self._modules().items():
            module.load_state_dict(point["modules"][name])
        for name, opt in self._optimizers().items():
            opt.load_state_dict(point["optimizers"][name])
        self._set_counters(point["counters"])
        self.replay.rollback(point["replay"])
        if self.collector is not None:
            # The partial iteration's open transition and episode are gone with it.
            self.collector._open = None
            self.collector.needs_reset = True

    def evaluation_used_training_env(self) -> None:
        if self.collector is not None:
            self.collector.needs_reset = True
