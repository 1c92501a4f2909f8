"""Whether a bounded residual can carry the base to the expert: on every frame of the demonstrations, the
gap between the demonstrated action and the base's own action there, against the residual's bound.

A refined action is `a_base + action_scale * r` with |r| <= 1 (tanh), so on a demo frame the residual can
execute the expert's action only where |a_demo - a_base| <= action_scale on every dimension it moves. The
demos are the expert's own states, where the base, trained to imitate it, errs least; a gap that already
exceeds the bound there leaves the residual no way to reproduce the expert, while a gap far inside it (and
near the exploration noise) says the bound is not what keeps refinement from lifting the base.

The base's actions are those the off-policy learner's replay holds (`lerobot_korr.rl.demos`, step 0 of a
fresh chunk at each frame); with the run's `--td3.demo_relabel_cache` and seed they are read from the cache
instead of recomputed (35 minutes on 2 cores otherwise).

    python experiments/residual_headroom.py \\
        --policy=runs/resip_vs_korr/resip_td3/checkpoints/000008/pretrained_model \\
        --demos=runs/resip_vs_korr/demos/one_leg_low300 \\
        --cache=runs/resip_vs_korr/demo_relabel_cache --seed=1000 \\
        --output=results/residual_headroom/one_leg_low300.json

Reported in the base's normalized action units, per action part (position, the 6D rotation's moving and
constant entries, gripper): quantiles of |a_demo - a_base| and the fraction of frames within the bound;
the 3D position gap in mm; the fraction of frames whose whole gap on the residual's dimensions is within
the bound; the angle between the two rotation targets in degrees; and the position and rotation gaps by
tenth of the episode.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

QUANTILES = (0.5, 0.9, 0.99)


def gap_summary(gap: np.ndarray, bound: float) -> dict[str, float]:
    """Quantiles of |gap| (all its entries) and the fraction of entries within `bound`."""
    size = np.abs(gap).ravel()
    row = {f"p{round(q * 100)}": float(np.quantile(size, q)) for q in QUANTILES}
    row["mean"] = float(size.mean())
    row["within_bound"] = float((size <= bound).mean())
    return row


def by_tenth(values: np.ndarray, tenth: np.ndarray) -> list[float | None]:
    """The mean of `values` in each tenth 0..9 of the episode (None for a tenth with no frame)."""
    return [float(values[tenth == k].mean()) if np.any(tenth == k) else None for k in range(10)]


def rotation_gap_deg(raw_a: np.ndarray, raw_b: np.ndarray) -> np.ndarray:
    """The angle (degrees) between the rotation targets of env actions raw_a and raw_b (N, A), row by row,
    each 6D rotation made a matrix as the env does."""
    from lerobot_korr.envs.furniture_env import ACTION_PARTS
    from lerobot_korr.envs.rotations import matrix_from_rot6d

    rot = ACTION_PARTS["rot"]
    angles = np.empty(len(raw_a))
    for i, (a, b) in enumerate(zip(raw_a[:, rot], raw_b[:, rot], strict=True)):
        relative = matrix_from_rot6d(a).T @ matrix_from_rot6d(b)
        angles[i] = np.degrees(np.arccos(np.clip((np.trace(relative) - 1.0) / 2.0, -1.0, 1.0)))
    return angles


def headroom(
    a_demo: np.ndarray,
    a_base: np.ndarray,
    episode: np.ndarray,
    position_mm_per_unit: np.ndarray,
    residual_dims: list[int],
    action_scale: float,
    rotation_deg: np.ndarray | None = None,
) -> dict:
    """The gaps a_demo - a_base (N, A) of frames labelled with `episode` (N,), against `action_scale`.
    `position_mm_per_unit`: mm of the env's position target per normalized unit, per axis (3,);
    `rotation_deg`: each frame's angle between the two actions' rotation targets, if known (N,)."""
    from lerobot_korr.envs.furniture_env import ACTION_PARTS

    gap = a_demo - a_base
    rot = np.arange(ACTION_PARTS["rot"].start, ACTION_PARTS["rot"].stop)
    # The 6D rotation's entries the base's data holds constant move nothing (residual_action_dims leaves
    # them out); they are reported apart so that they do not dilute the moving ones.
    rot_moving = [int(d) for d in rot if d in residual_dims]
    rot_constant = [int(d) for d in rot if d not in residual_dims]
    parts = {
        "pos": list(range(ACTION_PARTS["pos"].start, ACTION_PARTS["pos"].stop)),
        "rot_moving": rot_moving,
        "rot_constant": rot_constant,
        "grip": list(range(ACTION_PARTS["grip"].start, ACTION_PARTS["grip"].stop)),
    }
    position_mm = np.linalg.norm(gap[:, parts["pos"]] * position_mm_per_unit, axis=1)
    inside = np.all(np.abs(gap[:, residual_dims]) <= action_scale, axis=1)

    # Each frame's place in its episode, in tenths: where along the task the base departs from the expert.
    progress = np.zeros(len(episode))
    for e in np.unique(episode):
        frames = np.flatnonzero(episode == e)
        progress[frames] = np.arange(len(frames)) / max(len(frames) - 1, 1)
    tenth = np.minimum((progress * 10).astype(int), 9)
    rotation = {}
    if rotation_deg is not None:
        rotation = {
            "rotation_gap_deg": {
                **{f"p{round(q * 100)}": float(np.quantile(rotation_deg, q)) for q in QUANTILES},
                "mean": float(rotation_deg.mean()),
            },
            "rotation_gap_deg_by_tenth": by_tenth(rotation_deg, tenth),
        }
    return {
        "frames": len(gap),
        "episodes": int(len(np.unique(episode))),
        "action_scale": action_scale,
        "residual_dims": residual_dims,
        "parts": {name: gap_summary(gap[:, dims], action_scale) for name, dims in parts.items() if dims},
        "position_gap_mm": {
            **{f"p{round(q * 100)}": float(np.quantile(position_mm, q)) for q in QUANTILES},
            "mean": float(position_mm.mean()),
        },
        "position_bound_mm_per_axis": [float(action_scale * s) for s in position_mm_per_unit],
        "frames_within_bound_on_residual_dims": float(inside.mean()),
        "position_gap_mm_by_tenth": by_tenth(position_mm, tenth),
        "within_bound_by_tenth": by_tenth(inside.astype(float), tenth),
        **rotation,
    }


def measure(policy_path: str, demos: str, cache: str | None, seed: int) -> dict:
    import torch

    from lerobot_korr.rl.demos import demo_actions, demo_columns
    from lerobot_korr.scripts.evaluate import load_policy

    policy = load_policy(policy_path)
    base = policy.frozen_base
    columns = demo_columns(policy, demos)
    _, a_base, a_demo = demo_actions(policy, columns, seed, cache)

    # mm per normalized unit of each position axis: the post-processor is affine per dimension.
    n = policy.action_dim
    probe = torch.stack([torch.zeros(n), torch.ones(n)]).to(base.device)
    mapped = policy.unnormalize_action(probe).float().cpu().numpy()
    mm_per_unit = np.abs(mapped[1, :3] - mapped[0, :3]) * 1000.0

    raw_base = policy.unnormalize_action(a_base.to(base.device)).float().cpu().numpy()
    rotation_deg = rotation_gap_deg(columns["action"].numpy(), raw_base)

    residual_dims = [int(d) for d in np.flatnonzero(policy.residual.action_mask.cpu().numpy() > 0)]
    return {
        "policy": policy_path,
        "demos": demos,
        "seed": seed,
        "base_sampling": {
            k: getattr(policy.config, k)
            for k in ("base_noise_scheduler", "base_num_inference_steps", "base_initial_noise")
        },
        **headroom(
            a_demo.numpy(),
            a_base.float().cpu().numpy(),
            columns["episode_index"].numpy(),
            mm_per_unit,
            residual_dims,
            float(policy.config.action_scale),
            rotation_deg,
        ),
    }


def main(argv: list[str] | None = None) -> int:
    from lerobot_korr.rl.evaluation import git_revision, machine_description, write_json_record

    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--policy", required=True, help="a korr save: its base, sampler and action_scale")
    parser.add_argument("--demos", required=True, help="a LeRobot demo dataset (folder or repo id)")
    parser.add_argument("--cache", default=None, help="the relabel cache folder (--td3.demo_relabel_cache)")
    parser.add_argument("--seed", type=int, default=1000, help="the relabelling seed (the run's --seed)")
    parser.add_argument("--output", required=True)
    args = parser.parse_args(argv)
    args_given = sys.argv[1:] if argv is None else argv

    import torch

    torch.set_num_threads(1)  # beside a training run on 2 cores
    t0 = time.perf_counter()
    record = measure(args.policy, args.demos, args.cache, args.seed)
    record.update(
        command=" ".join(["python experiments/residual_headroom.py", *args_given]),
        git_revision=git_revision(Path(__file__).parent),
        machine=machine_description(),
        wall_s=round(time.perf_counter() - t0, 1),
    )
    write_json_record(Path(args.output), record)
    parts = record["parts"]
    print(f"{record['frames']} demo frames of {record['episodes']} episodes; bound {record['action_scale']}")
    for name, row in parts.items():
        print(
            f"  {name:13s} |gap| p50 {row['p50']:.4f}  p90 {row['p90']:.4f}  p99 {row['p99']:.4f}  "
            f"within bound {row['within_bound']:.1%}"
        )
    gap = record["position_gap_mm"]
    print(f"  position gap (mm, 3D): p50 {gap['p50']:.1f}  p90 {gap['p90']:.1f}  p99 {gap['p99']:.1f}")
    inside = record["frames_within_bound_on_residual_dims"]
    print(f"  frames within the bound on every residual dimension: {inside:.1%}")
    tenths = " ".join("-" if v is None else f"{v:.1f}" for v in record["position_gap_mm_by_tenth"])
    print(f"  position gap by tenth of the episode (mm): {tenths}")
    rot = record["rotation_gap_deg"]
    print(f"  rotation gap (degrees): p50 {rot['p50']:.2f}  p90 {rot['p90']:.2f}  p99 {rot['p99']:.2f}")
    tenths = " ".join("-" if v is None else f"{v:.2f}" for v in record["rotation_gap_deg_by_tenth"])
    print(f"  rotation gap by tenth of the episode (degrees): {tenths}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
