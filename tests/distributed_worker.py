"""One rank of the two-process equivalence check in `test_rl_distributed.py` (run as a script, not collected).

Every rank builds the same small `korr` policy, generates the same fixed rollout of all `NUM_ENVS` envs,
keeps its own envs' columns (computing GAE on them itself), runs `ppo_update` with the run's
`Distributed`, and writes its parameters and update statistics; rank 0 also writes what the reward
normalizer and the evaluation gathering produce. Without `WORLD_SIZE` in the environment it is the single
process holding every env: the reference.

    python tests/distributed_worker.py <base_dir> <out_dir>
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch
from safetensors.torch import save_file

sys.path.insert(0, str(Path(__file__).resolve().parent))

NUM_STEPS, NUM_ENVS = 8, 4


def rollout_data(policy, generator: torch.Generator) -> dict[str, torch.Tensor]:
    """A fixed rollout of every env: states, base actions, the policy's residual samples, sparse rewards
    and a few episode ends (so the dynamics mask and GAE see resets)."""
    shape = (NUM_STEPS, NUM_ENVS)
    x = torch.randn(*shape, policy.state_dim, generator=generator)
    a_base = torch.randn(*shape, policy.action_dim, generator=generator)
    with torch.no_grad():  # the residual the policy itself samples (from the global RNG, seeded alike)
        out = policy.get_action_and_value(x.flatten(0, 1), a_base.flatten(0, 1))
    residual = out.residual.reshape(*shape, policy.action_dim)
    done = torch.zeros(shape)
    done[3, 0] = done[5, 2] = done[6, 3] = 1.0
    return {
        "x": x,
        "a_base": a_base,
        "residual": residual,
        "a_exe": policy.executed_action(a_base, residual),
        "log_prob": out.log_prob.reshape(shape),
        "value": out.value.reshape(shape),
        "reward": (torch.rand(shape, generator=generator) < 0.3).float(),
        "done": done,
        "x_last": torch.randn(NUM_ENVS, policy.state_dim, generator=generator),
    }


def main() -> None:
    base_dir, out_dir = Path(sys.argv[1]), Path(sys.argv[2])
    from rl_fixtures import train_config

    from lerobot_korr.rl.buffer import RolloutBuffer
    from lerobot_korr.rl.distributed import Distributed
    from lerobot_korr.rl.normalize import RewardNormalizer
    from lerobot_korr.rl.rollout import EpisodeStats
    from lerobot_korr.rl.trainer import default_make_policy
    from lerobot_korr.rl.update import make_optimizers, ppo_update

    torch.set_num_threads(1)
    dist = Distributed.from_environment("cpu", timeout_s=60)
    cfg = train_config(
        out_dir,
        base_dir,
        num_envs=NUM_ENVS,
        steps_per_iteration=NUM_STEPS,
        # Several minibatches (so a rank's share of one varies) and more epochs than the KL stop allows
        # (it stops this update after 4 of 8 epochs).
        ppo={"update_epochs": 8, "num_minibatches": 4, "lr_actor": 5e-5, "target_kl": 0.01},
    )
    cfg.validate()
    torch.manual_seed(0)
    policy = default_make_policy(cfg, None)
    opt = make_optimizers(policy, cfg)
    data = rollout_data(policy, torch.Generator().manual_seed(1))

    first, count = dist.env_slice(NUM_ENVS)
    mine = slice(first, first + count)
    buffer = RolloutBuffer(
        NUM_STEPS, count, policy.state_dim, policy.action_dim, env_offset=first, total_envs=NUM_ENVS
    )
    for t in range(NUM_STEPS):
        buffer.add(
            *(data[k][t, mine] for k in ("x", "a_base", "residual", "a_exe", "log_prob", "value")),
            data["reward"][t, mine],
            data["done"][t, mine],
        )
    with torch.no_grad():
        next_value = policy.get_value(data["x_last"][mine])
    buffer.finish(data["x_last"][mine], next_value, cfg.ppo.gamma, cfg.ppo.gae_lambda)

    # This rank's rows in each minibatch of the first epoch (the update draws the same order).
    shares = [mb.size for mb in buffer.minibatches(cfg.ppo.num_minibatches, torch.Generator().manual_seed(2))]
    before = [p.detach().clone() for p in [*opt.actor_params, *opt.critic_params]]
    stats = ppo_update(policy, buffer, opt, cfg, torch.Generator().manual_seed(2), dist=dist)
    after = [*opt.actor_params, *opt.critic_params]
    moved = max(float((a.detach() - b).abs().max()) for a, b in zip(after, before, strict=True))

    # Reward normalization: each rank scales its envs' rewards with the statistics of all envs.
    normalizer = RewardNormalizer(
        count, gamma=0.9, clip=10.0, enabled=True, sum_over_ranks=lambda m: dist.sum_small(m, "test")
    )
    scaled = torch.stack(
        [normalizer(data["reward"][t, mine], data["done"][t, mine]) for t in range(NUM_STEPS)]
    )
    scaled_all = torch.cat(dist.gather(scaled, "test"), dim=1)

    # Evaluation episodes: every rank's share, gathered in rank order.
    ep_first, ep_count = dist.share(5)
    local = EpisodeStats(
        returns=[float(ep_first + i) for i in range(ep_count)],
        lengths=[1] * ep_count,
        successes=[False] * ep_count,
    )
    episodes = EpisodeStats.merged(dist.gather(local, "test")).returns

    out_dir.mkdir(parents=True, exist_ok=True)
    params = {f"p{i}": p.detach().clone() for i, p in enumerate([*opt.actor_params, *opt.critic_params])}
    save_file(params, out_dir / f"params_rank{dist.rank}.safetensors")
    report = {
        "stats": stats,
        "scaled_rewards": scaled_all.tolist(),
        "episodes": episodes,
        "world_size": dist.world_size,
        "minibatch_shares": shares,
        "largest_parameter_change": moved,
        "comm_calls": dist.comm.calls,
    }
    (out_dir / f"report_rank{dist.rank}.json").write_text(json.dumps(report))
    dist.close()


if __name__ == "__main__":
    main()
