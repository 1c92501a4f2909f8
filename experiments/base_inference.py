"""How to sample the base: diffusion scheduler, inference steps and actions executed per chunk, measured.

A diffusion base is trained with DDPM's 100 noise levels; sampling is a choice made after training:
DDPM or DDIM with fewer steps runs the same epsilon-prediction network at a fraction of the cost, and
executing fewer actions of each chunk closes the loop more often (the variants `act32`/`act16` need a
horizon-64 base like the first run's, runs/dp_one_leg_low; the committed base has horizon 16). This
script scores each sampling variant of one or more checkpoints on the selection seeds (100,000+, never
used by the base table's seeds 200,000+):

    python experiments/base_inference.py run --checkpoint=runs/dp_one_leg_low/checkpoints/020000
    python experiments/base_inference.py report
    python experiments/base_inference.py fidelity --checkpoint=runs/dp_one_leg_low/checkpoints/020000

At a base's low success rates the episodes cannot tell samplers apart, so `fidelity` measures the
sampler itself, offline: on fixed demonstration frames (their observation windows, from the
dataset the base was trained on), each variant's executed chunk against the expert's recorded actions
(mean squared error in the policy's normalized action space, same noise seed for every variant), and
the time one batched chunk takes. `--dataset_root`/`--repo_id` pick other frames, e.g. demos no
training used, collected at this revision:

    lerobot-korr-collect --task=one_leg --randomness=low --num_episodes=24 --seed=300000 \
        --repo_id=local/one_leg_low_heldout --root=outputs/datasets/one_leg_low_heldout

A variant is the checkpoint's folder with only `config.json` changed (the weights are linked, not
copied), so what is measured is exactly what `policies/dp_one_leg_low` would hold with that config.
Each result is a `lerobot-korr-eval` record in results/base_dp_one_leg_low/selection/.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
OUT = REPO / "results" / "base_dp_one_leg_low" / "selection"
VARIANT_ROOT = REPO / "outputs" / "base_inference"
SEED = 100_000
TRAINING_DEMOS = "local/one_leg_low200"
# name -> (noise_scheduler_type, num_inference_steps, n_action_steps); None steps = all 100 (DDPM)
VARIANTS: dict[str, tuple[str, int | None, int]] = {
    "ddpm100_act32": ("DDPM", None, 32),
    "ddpm16_act32": ("DDPM", 16, 32),
    "ddpm16_act16": ("DDPM", 16, 16),
    "ddpm16_act8": ("DDPM", 16, 8),
    "ddpm16_act4": ("DDPM", 16, 4),
    "ddpm100_act8": ("DDPM", None, 8),
    "ddim16_act32": ("DDIM", 16, 32),
    "ddim16_act16": ("DDIM", 16, 16),
    "ddim16_act8": ("DDIM", 16, 8),
    "ddim8_act8": ("DDIM", 8, 8),
    "ddim8_act32": ("DDIM", 8, 32),
    "ddim4_act32": ("DDIM", 4, 32),
}


def pretrained_folder(checkpoint: Path) -> Path:
    """The policy folder of `checkpoint`: itself, or its pretrained_model (lerobot-train's layout)."""
    source = checkpoint / "pretrained_model" if (checkpoint / "pretrained_model").is_dir() else checkpoint
    if not (source / "config.json").is_file():
        raise FileNotFoundError(f"{source} holds no config.json: not a LeRobot checkpoint")
    return source


def variant_dir(checkpoint: Path, name: str) -> Path:
    """`checkpoint` (a pretrained_model folder or its parent) with config.json set to variant `name`."""
    source = pretrained_folder(checkpoint)
    scheduler, steps, n_action = VARIANTS[name]
    target = VARIANT_ROOT / f"{checkpoint_label(checkpoint)}_{name}"
    target.mkdir(parents=True, exist_ok=True)
    for item in source.iterdir():
        link = target / item.name
        if item.name != "config.json" and not link.exists():
            link.symlink_to(item.resolve())
    config = json.loads((source / "config.json").read_text())
    config.update(noise_scheduler_type=scheduler, num_inference_steps=steps, n_action_steps=n_action)
    (target / "config.json").write_text(json.dumps(config, indent=4) + "\n")
    return target


def checkpoint_label(checkpoint: Path) -> str:
    """`step020000` for the first run's checkpoints (runs/dp_one_leg_low), `h16-step002000` for those of
    runs/dp_one_leg_low_h16, and so on: the run's suffix names it."""
    folder = checkpoint.parent if checkpoint.name == "pretrained_model" else checkpoint
    name = folder.name
    if not name.isdigit():
        return name
    run = folder.parent.parent.name if folder.parent.name == "checkpoints" else ""
    suffix = run.removeprefix("dp_one_leg_low").lstrip("_").replace("_", "-")
    return f"{suffix + '-' if suffix else ''}step{int(name):06d}"


def run(checkpoints: list[Path], variants: list[str], episodes: int, num_workers: int, seed: int) -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    for checkpoint in checkpoints:
        for name in variants:
            out = OUT / f"{checkpoint_label(checkpoint)}_{name}_low_wo_{seed}.json"
            if out.exists():
                continue
            policy = variant_dir(checkpoint, name)
            command = [
                str(BIN / "lerobot-korr-eval"),
                f"--policy.path={policy.relative_to(REPO)}",
                "--env.task=one_leg",
                "--env.randomness=low",
                "--env.disturbance=false",
                f"--seed={seed}",
                f"--n_episodes={episodes}",
                "--num_envs=8",
                f"--num_workers={num_workers}",
                "--torch_num_threads=1",
                f"--output={out.relative_to(REPO)}",
            ]
            print("+", " ".join(command), flush=True)
            if subprocess.run(command, cwd=REPO).returncode != 0:
                sys.exit(1)


def fidelity(
    checkpoint: Path, dataset_root: Path, repo_id: str, frames: int, seed: int, variants: list[str]
) -> dict:
    """Each variant's executed-chunk error against the demos and its chunk time (see the docstring)."""
    import time

    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_korr.imitation.frames import InMemoryFrames

    source = pretrained_folder(checkpoint)
    config = PreTrainedConfig.from_pretrained(source)
    preprocessor, postprocessor = make_pre_post_processors(config, pretrained_path=str(source))

    data = InMemoryFrames.for_policy(LeRobotDataset(repo_id, root=dataset_root), config, preprocessor)
    # MIN_MAX normalization maps the base's [min, max] to [-1, 1]: half its range gives metres back.
    stats = next(step.stats for step in postprocessor.steps if getattr(step, "stats", None))["action"]
    half_range = (torch.as_tensor(stats["max"]) - torch.as_tensor(stats["min"])).float() / 2
    chosen = torch.randperm(len(data), generator=torch.Generator().manual_seed(seed))[:frames]
    batch = data.batch(data.sample_indices[chosen])
    observations = {key: batch[key] for key in config.input_features}
    rows = {}
    for name in variants:
        policy = DiffusionPolicy.from_pretrained(variant_dir(checkpoint, name)).eval()
        n_action = policy.config.n_action_steps
        start = policy.config.n_obs_steps - 1
        target = batch["action"][:, start : start + n_action]
        valid = ~batch["action_is_pad"][:, start : start + n_action]
        torch.manual_seed(seed)
        with torch.no_grad():
            t0 = time.perf_counter()
            chunk = policy.diffusion.generate_actions(observations)
            per_frame = (time.perf_counter() - t0) / frames
        error = ((chunk - target) ** 2).mean(-1)
        first8 = valid[:, :8]
        position = ((chunk - target)[..., :3] * half_range[:3]).norm(dim=-1)[:, :8][first8]
        rows[name] = {
            "mse_executed": float(error[valid].mean()),
            "mse_first_8": float(error[:, :8][first8].mean()),
            "position_error_mm_first_8": {
                "median": round(float(position.median()) * 1000, 2),
                "p90": round(float(position.quantile(0.9)) * 1000, 2),
            },
            "chunk_ms_per_frame": round(per_frame * 1000, 2),
            "env_steps_per_chunk": n_action,
        }
        print(name, rows[name], flush=True)
    record = {
        "checkpoint": str(checkpoint),
        "dataset": repo_id,
        "dataset_root": str(dataset_root),
        "frames": frames,
        "seed": seed,
        "variants": rows,
        "command": " ".join(["python", *sys.argv]),
    }
    from lerobot_korr.rl.evaluation import git_revision, machine_description

    record.update(git_revision=git_revision(REPO), machine=machine_description())
    suffix = "" if variants == list(VARIANTS) else "_" + "_".join(variants)
    if repo_id != TRAINING_DEMOS:
        suffix += "_" + repo_id.rsplit("/", 1)[-1]
    out = OUT / f"{checkpoint_label(checkpoint)}_sampler_fidelity_seed{seed}{suffix}.json"
    out.write_text(json.dumps(record, indent=2) + "\n")
    return record


def report() -> str:
    rows = [
        "| checkpoint | variant | success | 95 % CI | episodes | wall s | env steps/s |",
        "|---|---|---|---|---|---|---|",
    ]
    for path in sorted(OUT.glob("*step*_*_low_wo_*.json")):
        r = json.loads(path.read_text())
        label, _, rest = path.stem.partition("_")
        variant = rest.rsplit("_low_wo_", 1)[0]
        if variant not in VARIANTS:
            continue
        lo, hi = r["ci95"]
        rows.append(
            f"| {label} | {variant} | {r['successes']}/{r['episodes']} = {r['success']:.1%} "
            f"| {lo:.1%}–{hi:.1%} | {r['episodes']} | {r['wall_s']:.0f} "
            f"| {r['env_steps'] / r['wall_s']:.0f} |"
        )
    table = "\n".join(rows) + "\n"
    fid = [
        "| checkpoint | frames | seed | variant | MSE first 8 actions | MSE executed chunk "
        "| position error first 8, median / p90 mm | ms per frame |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for path in sorted(OUT.glob("*step*_sampler_fidelity_seed*.json")):
        r = json.loads(path.read_text())
        for name, v in r["variants"].items():
            pos = v.get("position_error_mm_first_8")
            position = f"{pos['median']:.1f} / {pos['p90']:.1f}" if pos else "—"
            fid.append(
                f"| {checkpoint_label(Path(r['checkpoint']))} "
                f"| {r['frames']} of {r['dataset'].rsplit('/', 1)[-1]} "
                f"| {r['seed']} | {name} | {v['mse_first_8']:.4f} | {v['mse_executed']:.4f} "
                f"| {position} | {v['chunk_ms_per_frame']:.1f} |"
            )
    (OUT / "inference.md").write_text(
        "Base sampling variants on the selection seeds (one_leg low w/o, seeds 100000+), "
        "`python experiments/base_inference.py report`; commands and revisions are in each JSON.\n\n"
        + table
        + "\nSampler fidelity offline (`fidelity`): each variant's chunk against the expert's actions on "
        "demo frames, normalized action space; ms per frame of one batched chunk, one thread.\n\n"
        + "\n".join(fid)
        + "\n"
    )
    return table + "\n" + "\n".join(fid) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="stage", required=True)
    run_p = sub.add_parser("run", help="evaluate every missing (checkpoint, variant) pair")
    run_p.add_argument("--checkpoint", type=Path, action="append", required=True)
    run_p.add_argument("--variant", action="append", choices=sorted(VARIANTS))
    run_p.add_argument("--episodes", type=int, default=32)
    run_p.add_argument("--num_workers", type=int, default=1)
    run_p.add_argument("--seed", type=int, default=SEED, help="first seed (selection seeds are 100000+)")
    sub.add_parser("report", help="write results/base_dp_one_leg_low/selection/inference.md")
    fid = sub.add_parser("fidelity", help="each variant's chunk error on demo frames, offline")
    fid.add_argument("--checkpoint", type=Path, required=True)
    fid.add_argument("--dataset_root", type=Path, default=REPO / "outputs/datasets/one_leg_low200")
    fid.add_argument("--repo_id", default=TRAINING_DEMOS)
    fid.add_argument("--frames", type=int, default=512)
    fid.add_argument("--seed", type=int, default=0)
    fid.add_argument("--variant", action="append", choices=sorted(VARIANTS))
    args = parser.parse_args()
    if args.stage == "run":
        run(args.checkpoint, args.variant or list(VARIANTS), args.episodes, args.num_workers, args.seed)
    if args.stage == "fidelity":
        import torch

        torch.set_num_threads(1)
        variants = args.variant or list(VARIANTS)
        fidelity(args.checkpoint, args.dataset_root, args.repo_id, args.frames, args.seed, variants)
        return
    print(report())


if __name__ == "__main__":
    main()
