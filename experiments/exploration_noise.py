"""How much exploration noise the base survives: the success of PPO's *sampled* actions before any
training, against the success of the mean (the base itself).

A fresh `korr` around the base has a zero residual mean, so its deterministic episodes are the base's.
PPO's rollouts instead execute `a_base + action_scale * (mean + exp(log_std) * noise)`; if that noise
alone makes the episodes fail, the sparse reward never arrives and the residual has nothing to learn
from. This script measures that success at each `--log_std`, optionally with the noise on some action
dimensions only (`--dims`: pos, rot, grip, all), on seeds no training, selection or table used:

    python experiments/exploration_noise.py run --log_std=-1,-2,-3 --seed=400000 --episodes=64
    python experiments/exploration_noise.py run --log_std=-2 --dims=pos,rot --seed=400000 --episodes=64
    python experiments/exploration_noise.py run --deterministic --seed=400000 --episodes=64
    # another base or noise shape: policy flags as `lerobot-korr-train` takes them, under a --name
    python experiments/exploration_noise.py run --name=det_chunk_arm --log_std=-3 \
        --set=--policy.base_noise_scheduler=DDIM --set=--policy.base_initial_noise=zero ...
    python experiments/exploration_noise.py report   # results/exploration_noise_one_leg_low.md

Each setting is one JSON record under results/exploration_noise/ (skipped when it exists).
"""

from __future__ import annotations

import argparse
import json
import math
import shlex
import sys
import time
from pathlib import Path

from lerobot_korr.envs.furniture_env import ACTION_DIM, ACTION_PARTS

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "train" / "korr_one_leg_low.yaml"
OUT = REPO / "results" / "exploration_noise"
REPORT = REPO / "results" / "exploration_noise_one_leg_low.md"
DIMS = {
    **{name: range(part.start, part.stop) for name, part in ACTION_PARTS.items()},
    "all": range(ACTION_DIM),
}


def record_path(
    out: Path, log_std: float | None, dims: str, seed: int, episodes: int, name: str | None = None
) -> Path:
    noise = "mean" if log_std is None else f"logstd{log_std:+g}_{dims}"
    return out / f"{name + '_' if name else ''}{noise}_{seed}_{episodes}.json"


def measure(
    base: str,
    log_std: float | None,
    dims: str,
    seed: int,
    episodes: int,
    num_envs: int,
    flags: list[str] | None = None,
    name: str | None = None,
) -> dict:
    """Episodes seed..seed+episodes-1 of the fresh korr, sampled at `log_std` on `dims` (None: the mean);
    `flags` are policy flags as `lerobot-korr-train` takes them (another sampler of the base, noise held
    over a chunk, fewer acted dimensions), recorded under `name`."""
    import draccus
    import torch

    import lerobot_korr  # noqa: F401  (registers `korr` and `furniture`)
    from lerobot_korr.envs import make_vector_env
    from lerobot_korr.policy.modeling_korr import KORRPolicy
    from lerobot_korr.rl.config import KORRTrainConfig, env_episode_length
    from lerobot_korr.rl.evaluation import git_revision, machine_description, wilson_interval
    from lerobot_korr.rl.rollout import evaluate

    cfg = draccus.parse(
        KORRTrainConfig,
        config_path=str(CONFIG),
        args=[f"--policy.base_policy_path={base}", "--output_dir=/nonexistent-unused", *(flags or [])],
    )
    torch.set_num_threads(1)
    policy = KORRPolicy(cfg.policy).eval()
    if log_std is not None:
        with torch.no_grad():
            # Dimensions without noise get a log std so low that their samples are their mean.
            wanted = torch.full_like(policy.residual.actor_log_std, -30.0)
            for d in DIMS[dims]:
                wanted[..., d] = log_std
            policy.residual.actor_log_std.copy_(wanted)
    vec_env = make_vector_env(cfg.env, num_envs=num_envs, num_workers=1)
    torch.manual_seed(seed)
    start = time.perf_counter()
    try:
        stats = evaluate(
            policy,
            vec_env,
            num_envs,
            episodes,
            seed,
            "cpu",
            int(env_episode_length(cfg.env)) + 1,
            deterministic=log_std is None,
        )
    finally:
        vec_env.close()
    k = int(sum(stats.successes))
    return {
        "base": base,
        "name": name,
        "flags": list(flags or []),
        "exploration_noise": cfg.policy.exploration_noise,
        "log_std": log_std,
        "dims": None if log_std is None else dims,
        "action_scale": cfg.policy.action_scale,
        "seeds": [seed, seed + episodes - 1],
        "episodes": episodes,
        "successes": k,
        "success": k / episodes,
        # Per seed, in order: two settings on the same seeds pair episode by episode (McNemar).
        "episode_success": [bool(s) for s in stats.successes],
        "ci95": list(wilson_interval(k, episodes)),
        "wall_s": round(time.perf_counter() - start, 1),
        "git_revision": git_revision(REPO),
        "machine": machine_description(),
    }


def report(out: Path) -> str:
    from lerobot_korr.rl.evaluation import wilson_interval

    groups: dict[tuple, list[dict]] = {}
    for path in sorted(out.glob("*.json")):
        rec = json.loads(path.read_text())
        groups.setdefault((rec.get("name"), rec["log_std"], rec["dims"]), []).append(rec)
    lines = [
        "# Exploration noise against the committed base, one_leg low w/o",
        "",
        "A fresh `korr` (zero residual mean) executing PPO's sampled actions, noise std",
        "`action_scale * exp(log_std)` of the normalized action on the named dimensions;",
        "`python experiments/exploration_noise.py run ...` / `report`; records: results/exploration_noise/.",
        "Rows with a setting name ran the policy flags their records list (e.g. the deterministic base and",
        "noise held over each chunk); compare rows only within one setting and machine (records say which).",
        "",
        "| setting | residual | noise std (normalized) | successes | success % [95 % CI] | seeds | machine |",
        "|---|---|---|---|---|---|---|",
    ]

    def order(key: tuple) -> tuple:
        name, log_std, dims = key
        return (name or "", log_std is not None, -(log_std or 0.0), dims or "")

    for key in sorted(groups, key=order):
        recs = groups[key]
        k, n = sum(r["successes"] for r in recs), sum(r["episodes"] for r in recs)
        lo, hi = wilson_interval(k, n)
        name, log_std, dims = key
        label = "mean (the base)" if log_std is None else f"sampled, log std {log_std:g}, {dims}"
        std = "0" if log_std is None else f"{recs[0]['action_scale'] * math.exp(log_std):.4f}"
        seeds = ", ".join(f"{r['seeds'][0]}–{r['seeds'][1]}" for r in recs)
        cell = f"{100 * k / n:.1f} [{100 * lo:.1f}, {100 * hi:.1f}]"
        setting = name or "committed base, per-step noise"
        machine = ", ".join(sorted({r.get("machine", {}).get("cpu", "?") for r in recs}))
        lines.append(f"| {setting} | {label} | {std} | {k}/{n} | {cell} | {seeds} | {machine} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("stage", choices=["run", "report"])
    parser.add_argument("--base", default="policies/dp_one_leg_low")
    parser.add_argument("--log_std", default="-1", help="comma-separated log stds to sample at")
    parser.add_argument("--dims", default="all", help=f"comma-separated, of {', '.join(DIMS)}")
    parser.add_argument("--deterministic", action="store_true", help="the mean (the base)")
    parser.add_argument("--seed", type=int, default=400_000)
    parser.add_argument("--episodes", type=int, default=64)
    parser.add_argument("--num_envs", type=int, default=16)
    parser.add_argument("--out", type=Path, default=OUT)
    parser.add_argument(
        "--set", action="append", default=[], metavar="FLAG", help="a policy flag, e.g. --set=--policy.x=y"
    )
    parser.add_argument("--name", help="the setting's name (required with --set): records and report rows")
    args = parser.parse_args(argv)
    if args.set and not args.name:
        parser.error("--set needs --name: records of different settings must not share a file")
    if args.stage == "report":
        REPORT.write_text(report(args.out))
        print(REPORT.read_text())
        return
    dims = args.dims.split(",")
    unknown = sorted(set(dims) - set(DIMS))
    if unknown:
        parser.error(f"unknown --dims {unknown}; valid: {', '.join(DIMS)}")
    settings = (
        [(None, "all")]
        if args.deterministic
        else [(float(s), d) for s in args.log_std.split(",") for d in dims]
    )
    from lerobot_korr.rl.evaluation import write_json_record

    for log_std, d in settings:
        path = record_path(args.out, log_std, d, args.seed, args.episodes, args.name)
        if path.exists():
            print(f"{path.relative_to(REPO) if path.is_relative_to(REPO) else path}: exists")
            continue
        rec = measure(args.base, log_std, d, args.seed, args.episodes, args.num_envs, args.set, args.name)
        rec["command"] = shlex.join(["python", "experiments/exploration_noise.py", *(argv or sys.argv[1:])])
        write_json_record(path, rec)
        keys = ("log_std", "dims", "seeds", "successes", "episodes", "wall_s")
        print(json.dumps({k: rec[k] for k in keys}))


if __name__ == "__main__":
    main()
