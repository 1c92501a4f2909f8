"""Residual behaviour cloning: the residual fitted, by least squares on the demonstrations, to carry the
base's action to the expert's on every demo frame, then run against its base on paired seeds.

The question is what the demos alone can give: `residual_headroom.py` found the expert's action within the
residual's bound on 94.5 % of the demo frames. If a residual that reproduces it there lifts the base, the
demos carry a correction the off-policy learner's critic has to find; if not, the base's failures lie on
states the demos do not cover, and only what the rollouts themselves reward can fix them.

    python experiments/residual_bc.py fit \\
        --policy=runs/resip_vs_korr/resip_td3/evaluated/000024/pretrained_model \\
        --demos=runs/resip_vs_korr/demos/one_leg_low300 --cache=runs/resip_vs_korr/demo_relabel_cache \\
        --seed=1000 --output=runs/resip_vs_korr/residual_bc/pretrained_model
    python experiments/residual_bc.py evaluate --policy=runs/resip_vs_korr/residual_bc/pretrained_model \\
        --name=residual_bc_low_wo --base_record=results/resip_vs_korr/eval/base_det_low_wo.json \\
        --n_episodes=400 --output=results/residual_bc

    python experiments/residual_bc.py score \\
        --policy=runs/resip_vs_korr/resip_td3/evaluated/000024/pretrained_model \\
        --demos=runs/resip_vs_korr/demos/one_leg_low300 --cache=runs/resip_vs_korr/demo_relabel_cache \\
        --output=results/residual_bc/resip_td3_it24_score.json

`fit` takes only the config of `--policy` (its base, sampler, `action_scale`, residual dimensions and
network) and starts from a fresh residual; one tenth of the demo episodes is held out to report how much
of the gap the fitted residual closes on frames it did not see. `--episodes=N` fits on the first N demo
episodes only (what fewer demos keep of the gain; the relabelling is the whole dataset's cache entry).
`evaluate` runs `lerobot-korr-eval` on the seeds and chunks the base's pooled record was made of (40
episodes each from 500000, as `resip_vs_korr.py evaluate` runs them), so the episodes pair one to one, and
writes the pooled record and the McNemar comparison, `<name>_vs_<the base record's name>.json` (the
"base" may be any policy's record, such as the fitted residual a later run started from); a base record of
fewer episodes than `--n_episodes` is first extended with its own recorded command.
`export` copies a save to a new folder (its base then named relative to that folder).
`score` measures how far any korr save's residual (a TD3 or PPO checkpoint's) goes toward the expert on the
demo frames: the share of the gap it closes, negative where it moves away.
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

BIN = Path(sys.executable).parent


def split_episodes(episode: np.ndarray, held_out: float, seed: int) -> np.ndarray:
    """A mask of the rows whose episode is in the held-out share (at least one episode when there are two)."""
    episodes = np.unique(episode)
    rng = np.random.default_rng(seed)
    n = max(1, round(held_out * len(episodes))) if len(episodes) > 1 else 0
    chosen = rng.choice(episodes, size=n, replace=False)
    return np.isin(episode, chosen)


@dataclass
class DemoGaps:
    """Every demo transition's state, base action and the gap the residual can execute there, as the
    off-policy learner's replay holds them (an episode's last frame without a next one left out)."""

    x: Any
    a_base: Any
    target: Any  # (a_demo - a_base) within the bound, zero off the residual's dimensions
    episode: np.ndarray


def demo_gaps(policy: Any, demos: str, cache: str | None, seed: int) -> DemoGaps:
    from lerobot_korr.rl.demos import demo_columns, demo_transitions

    columns = demo_columns(policy, demos)
    rows = demo_transitions(policy, columns, truncation_as_done=False, seed=seed, cache_dir=cache)
    x, a_base, a_demo = (rows[k][:, 0].float() for k in ("x", "a_base", "a_exe"))
    last = rows["ended"][:, 0].numpy()
    episode = np.cumsum(np.concatenate([[0], last[:-1]]))  # rows are episodes one after another
    scale = float(policy.config.action_scale)
    # What the residual can execute: the gap within the bound (tanh); the few frames past it (a 1 % tail of
    # large rotation gaps) would otherwise dominate the squares.
    target = (a_demo - a_base).clamp(-scale, scale) * policy.residual.action_mask.float()
    return DemoGaps(x, a_base, target, episode)


def gap_mse(policy: Any, gaps: DemoGaps, rows: Any) -> float:
    """Mean squared distance of the executed residual from the gap on `rows` (a mask or indices)."""
    import torch

    with torch.no_grad():
        executed = policy.config.action_scale * policy.residual_mean(gaps.x[rows], gaps.a_base[rows])
        return float((executed - gaps.target[rows]).pow(2).sum(-1).mean())


def fit(
    policy_path: str,
    demos: str,
    cache: str | None,
    seed: int,
    epochs: int,
    lr: float,
    batch_size: int,
    held_out: float,
    episodes: int | None = None,
) -> tuple[Any, dict]:
    """A fresh residual of `policy_path`'s config fitted to the demo gaps (of the first `episodes` demo
    episodes only, when given); the policy and a fit record."""
    import torch
    from tqdm import tqdm

    from lerobot_korr.policy.modeling_korr import KORRPolicy
    from lerobot_korr.scripts.evaluate import load_policy

    torch.manual_seed(seed)
    policy = KORRPolicy(load_policy(policy_path).config)
    gaps = demo_gaps(policy, demos, cache, seed)
    if episodes is not None:
        # Relabelled with the whole dataset (its cache entry), then cut: with a deterministic base these
        # are the actions a relabelling of the first `episodes` alone gives (up to rounding), at no cost.
        if episodes > int(gaps.episode.max()) + 1:
            raise ValueError(f"--episodes={episodes}, but {demos} holds {int(gaps.episode.max()) + 1}")
        keep = torch.from_numpy(gaps.episode < episodes)
        gaps = DemoGaps(gaps.x[keep], gaps.a_base[keep], gaps.target[keep], gaps.episode[keep.numpy()])
    test = torch.from_numpy(split_episodes(gaps.episode, held_out, seed))
    scale = float(policy.config.action_scale)
    zero_mse = {
        split: float(gaps.target[m].pow(2).sum(-1).mean())
        for split, m in (("train", ~test), ("held_out", test))
    }
    opt = torch.optim.Adam(policy.residual.actor_mean.parameters(), lr=lr)
    train_rows = torch.nonzero(~test).squeeze(1)
    generator = torch.Generator().manual_seed(seed)
    curve = []
    for _ in tqdm(range(epochs), desc="residual bc", unit="epoch"):
        order = train_rows[torch.randperm(len(train_rows), generator=generator)]
        for start in range(0, len(order), batch_size):
            idx = order[start : start + batch_size]
            executed = scale * policy.residual_mean(gaps.x[idx], gaps.a_base[idx])
            loss = (executed - gaps.target[idx]).pow(2).sum(-1).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        curve.append({"train": gap_mse(policy, gaps, ~test), "held_out": gap_mse(policy, gaps, test)})
    final = curve[-1]
    record = {
        "frames": int(len(gaps.x)),
        "episodes": int(gaps.episode.max() + 1),
        "held_out_frames": int(test.sum()),
        "action_scale": scale,
        "epochs": epochs,
        "lr": lr,
        "batch_size": batch_size,
        "zero_residual_gap_mse": zero_mse,
        "fitted_gap_mse": final,
        "gap_closed": {k: 1.0 - final[k] / zero_mse[k] for k in final},
        "curve": curve,
    }
    return policy.eval(), record


def score(policy_path: str, demos: str, cache: str | None, seed: int) -> dict:
    """How far a korr save's own residual (trained by any learner) goes toward the expert on the demo
    frames: the share of the gap it closes (negative: it moves away), the mean cosine between its executed
    residual and the gap, and the two sizes."""
    import torch

    from lerobot_korr.scripts.evaluate import load_policy

    policy = load_policy(policy_path)
    gaps = demo_gaps(policy, demos, cache, seed)
    with torch.no_grad():
        executed = policy.config.action_scale * policy.residual_mean(gaps.x, gaps.a_base)
    cosine = torch.nn.functional.cosine_similarity(executed, gaps.target, dim=-1, eps=1e-12)
    zero = float(gaps.target.pow(2).sum(-1).mean())
    return {
        "frames": int(len(gaps.x)),
        "gap_closed": 1.0 - float((executed - gaps.target).pow(2).sum(-1).mean()) / zero,
        "mean_cosine": float(cosine.mean()),
        "mean_abs_residual": float(executed.abs().sum(-1).mean() / policy.residual.action_mask.sum()),
        "mean_abs_gap": float(gaps.target.abs().sum(-1).mean() / policy.residual.action_mask.sum()),
    }


def save(policy: Any, directory: Path) -> None:
    """A korr save `lerobot-korr-eval --policy.path` loads: weights, config and processors."""
    from lerobot_korr.policy.processor_korr import make_korr_pre_post_processors

    directory.mkdir(parents=True, exist_ok=True)
    policy.save_pretrained(directory)
    for pipeline in make_korr_pre_post_processors(policy.config):
        pipeline.save_pretrained(directory)


def recorded_chunks(base: dict) -> list[tuple[int, int, str]]:
    """(first seed, episodes, command) of each `lerobot-korr-eval` run a pooled record was made of, by
    first seed."""
    return sorted((int(_flags(c)["--seed"]), int(_flags(c)["--n_episodes"]), c) for c in base["commands"])


def chunk_ranges(base: dict) -> list[tuple[int, int]]:
    """(first seed, episodes) of each `lerobot-korr-eval` run a pooled record was made of, by first seed."""
    return [(seed, episodes) for seed, episodes, _ in recorded_chunks(base)]


def _flags(command: str) -> dict[str, str]:
    return dict(a.split("=", 1) for a in shlex.split(command) if a.startswith("--") and "=" in a)


def chunk_command(
    template: str, start: int, episodes: int, output: Path, policy: str | None = None
) -> list[str]:
    """A pooled record's `lerobot-korr-eval` command rerun on `episodes` seeds from `start`, written to
    `output`; with `policy`, that korr save in place of the record's policy and its sampling flags (a save
    carries its own). Everything else, the env, the batch layout and the threads, stays as recorded."""
    words = shlex.split(template)
    command = [str(BIN / Path(words[0]).name)]
    for word in words[1:]:
        key = word.split("=", 1)[0]
        if key == "--seed":
            word = f"--seed={start}"
        elif key == "--n_episodes":
            word = f"--n_episodes={episodes}"
        elif key == "--output":
            word = f"--output={output}"
        elif policy is not None and key.startswith("--policy."):
            if key != "--policy.path":
                continue
            word = f"--policy.path={policy}"
        command.append(word)
    return command


def extended_base(base_record: Path, n_episodes: int, output: Path) -> tuple[dict, Path]:
    """The base's pooled record over `n_episodes` from its first seed. When its own record holds fewer, the
    record's command runs on the chunks that follow (of its chunk size, beside its chunks, one chunk that
    exists is kept) and all of them are pooled into `output`/<the record's name>. Returns the record and
    where it is."""
    from lerobot_korr.rl.evaluation import policy_fingerprint, pooled_record, write_json_record

    base = json.loads(base_record.read_text())
    if base["episodes"] >= n_episodes:
        return base, base_record
    chunks = recorded_chunks(base)
    first_seed, size, template = chunks[0]
    first = Path(_flags(template)["--output"])
    suffix = f"_{first_seed}.json"
    if not first.name.endswith(suffix):
        raise ValueError(f"{base_record}: its first chunk {first} is not named <name>{suffix}")
    recorded = base.get("policy_sha256")
    now = policy_fingerprint(base["policy"])
    if recorded is not None and now != recorded:
        raise ValueError(
            f"{base['policy']} has changed since {base_record} measured it (sha256 {now[:12]}, recorded "
            f"{recorded[:12]}): its record cannot be extended with episodes of another policy"
        )
    outputs = [Path(_flags(command)["--output"]) for _, _, command in chunks]
    last_seed, last_episodes, _ = chunks[-1]
    end = first_seed + n_episodes
    for start in range(last_seed + last_episodes, end, size):
        out = first.with_name(first.name[: -len(suffix)] + f"_{start}.json")
        if not out.exists():
            subprocess.run(chunk_command(template, start, min(size, end - start), out), check=True)
        outputs.append(out)
    missing = [str(o) for o in outputs if not o.exists()]
    if missing:
        raise FileNotFoundError(f"{base_record}: its chunk records {missing} are missing")
    pooled = pooled_record([json.loads(o.read_text()) for o in outputs])
    write_json_record(output / base_record.name, {**pooled, "policy_sha256": now})
    return pooled, output / base_record.name


def evaluate(policy: str, name: str, base_record: Path, n_episodes: int, output: Path) -> dict:
    """The policy on the seeds of the base's first chunks that hold `n_episodes`, each run with the base's
    command for it (a chunk of the policy's that exists is kept); its pooled record and the paired
    comparison with the base. A base record of fewer episodes is extended first (`extended_base`)."""
    from lerobot_korr.rl.evaluation import paired_comparison, pooled_record, write_json_record

    base, base_path = extended_base(base_record, n_episodes, output)
    mine = []
    for start, episodes, command in recorded_chunks(base):
        if sum(r["episodes"] for r in mine) >= n_episodes:
            break
        out = output / "chunks" / f"{name}_{start}.json"
        if not out.exists():
            subprocess.run(chunk_command(command, start, episodes, out, policy), check=True)
        mine.append(json.loads(out.read_text()))
    pooled = pooled_record(mine)
    write_json_record(output / f"{name}.json", pooled)
    n = pooled["episodes"]
    # The base's episodes on the same seeds (its record may go on past them).
    same = {**base, "seeds": pooled["seeds"], "episodes": n, "episode_success": base["episode_success"][:n]}
    return {
        "policy": pooled["policy"],
        "policy_success": [pooled["successes"], n],
        "base": str(base_path),
        "base_success": [int(sum(map(bool, same["episode_success"]))), n],
        "seeds": pooled["seeds"],
        **paired_comparison(pooled, same),
    }


def main(argv: list[str] | None = None) -> int:
    from lerobot_korr.rl.evaluation import git_revision, machine_description, write_json_record

    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="stage", required=True)
    f = sub.add_parser("fit")
    f.add_argument("--policy", required=True, help="a korr save whose config the fresh residual takes")
    f.add_argument("--demos", required=True)
    f.add_argument("--cache", default=None, help="the relabel cache folder (--td3.demo_relabel_cache)")
    f.add_argument("--seed", type=int, default=1000, help="the relabelling seed (the run's --seed)")
    f.add_argument("--epochs", type=int, default=40)
    f.add_argument("--lr", type=float, default=1e-3)
    f.add_argument("--batch_size", type=int, default=1024)
    f.add_argument("--held_out", type=float, default=0.1, help="share of demo episodes held out")
    f.add_argument("--episodes", type=int, default=None, help="fit on the first N demo episodes only")
    f.add_argument("--output", type=Path, required=True, help="the korr save to write")
    c = sub.add_parser("score")
    c.add_argument("--policy", required=True, help="a korr save whose residual is scored")
    c.add_argument("--demos", required=True)
    c.add_argument("--cache", default=None)
    c.add_argument("--seed", type=int, default=1000)
    c.add_argument("--output", type=Path, required=True, help="the JSON record to write")
    x = sub.add_parser("export", help="the save copied to another folder (policies/refined/...)")
    x.add_argument("--policy", required=True)
    x.add_argument("--output", type=Path, required=True, help="the folder to write (must not exist)")
    e = sub.add_parser("evaluate")
    e.add_argument("--policy", required=True)
    e.add_argument("--name", required=True)
    e.add_argument(
        "--base_record",
        type=Path,
        required=True,
        help="the base's pooled record (resip_vs_korr.py evaluate's)",
    )
    e.add_argument("--n_episodes", type=int, default=200)
    e.add_argument("--output", type=Path, required=True, help="folder of the records")
    args = parser.parse_args(argv)
    given = sys.argv[1:] if argv is None else argv
    provenance = {
        "command": " ".join(["python experiments/residual_bc.py", *given]),
        "git_revision": git_revision(Path(__file__).parent),
        "machine": machine_description(),
    }

    import torch

    torch.set_num_threads(1)  # beside a training run on 2 cores
    t0 = time.perf_counter()
    if args.stage == "fit":
        for name in ("epochs", "batch_size", "episodes"):
            if getattr(args, name) is not None and getattr(args, name) < 1:
                parser.error(f"--{name} must be positive, got {getattr(args, name)}")
        if not 0 < args.held_out < 1:
            parser.error(f"--held_out must be in (0, 1), got {args.held_out}")
        policy, record = fit(
            args.policy,
            args.demos,
            args.cache,
            args.seed,
            args.epochs,
            args.lr,
            args.batch_size,
            args.held_out,
            args.episodes,
        )
        save(policy, args.output)
        record.update(provenance, policy=args.policy, demos=args.demos, saved=str(args.output))
        record["wall_s"] = round(time.perf_counter() - t0, 1)
        write_json_record(args.output.parent / "fit.json", record)
        closed = record["gap_closed"]
        print(
            f"gap closed: {closed['train']:.1%} on the training frames, {closed['held_out']:.1%} held out; "
            f"saved {args.output}"
        )
    elif args.stage == "score":
        record = score(args.policy, args.demos, args.cache, args.seed)
        record.update(provenance, policy=args.policy, demos=args.demos)
        record["wall_s"] = round(time.perf_counter() - t0, 1)
        write_json_record(args.output, record)
        print(json.dumps({k: v for k, v in record.items() if isinstance(v, float | int)}, indent=1))
    elif args.stage == "export":
        if args.output.exists():
            parser.error(f"--output {args.output} exists: export writes a new folder only")
        from lerobot_korr.scripts.evaluate import load_policy

        # Written beside the target and renamed, so an interrupted export leaves no half folder; the
        # save names its base relative to the new place.
        tmp = args.output.with_name(f".tmp-{args.output.name}")
        shutil.rmtree(tmp, ignore_errors=True)
        save(load_policy(args.policy), tmp)
        tmp.rename(args.output)
        print(f"exported {args.policy} to {args.output}")
    else:
        comparison = evaluate(args.policy, args.name, args.base_record, args.n_episodes, args.output)
        comparison.update(provenance)
        write_json_record(args.output / f"{args.name}_vs_{args.base_record.stem}.json", comparison)
        print(json.dumps({k: v for k, v in comparison.items() if not isinstance(v, (dict, list))}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
