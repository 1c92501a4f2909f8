"""Stock `lerobot-train` against `lerobot-korr-train-base` on the same dataset, policy and batch.

    python benchmarks/bench_train_base.py --dataset_root=outputs/datasets/one_leg_low200 \\
        --repo_id=local/one_leg_low200 --steps=60

Both run the same LeRobot DiffusionPolicy config for `--steps` optimizer steps, one after another
in fresh processes with the same thread count; each is timed from its first to its last step (the
start-up, dataset loading and checkpoint writing are excluded), as steps/s and samples/s. Stock
lerobot-train is timed from its own log (`updt_s` + `data_s` per step, averaged over its log
intervals); ours from `metrics.jsonl`'s wall clock.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

POLICY_FLAGS = [
    "--policy.down_dims=[32,64,128]",
    "--policy.n_obs_steps=2",
    "--policy.horizon=16",
    "--policy.n_action_steps=8",
    "--policy.noise_scheduler_type=DDIM",
    "--policy.num_inference_steps=8",
]


def _run(cmd: list[str], threads: int) -> str:
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        sys.exit(f"failed: {' '.join(cmd)}\n{out.stderr[-3000:]}")
    return out.stdout + out.stderr


def stock(args, out: Path) -> float:
    log_freq = max(args.steps // 4, 1)
    text = _run(
        [
            str(Path(sys.executable).with_name("lerobot-train")),
            "--policy.type=diffusion",
            "--policy.device=cpu",
            "--policy.push_to_hub=false",
            *POLICY_FLAGS,
            f"--dataset.repo_id={args.repo_id}",
            f"--dataset.root={args.dataset_root}",
            f"--batch_size={args.batch_size}",
            f"--steps={args.steps}",
            f"--save_freq={args.steps}",
            f"--log_freq={log_freq}",
            "--env_eval_freq=0",
            f"--num_workers={args.num_workers}",
            "--wandb.enable=false",
            f"--output_dir={out}",
        ],
        args.threads,
    )
    updt = [float(x) for x in re.findall(r"updt_s:([0-9.]+)", text)]
    data = [float(x) for x in re.findall(r"data_s:([0-9.]+)", text)]
    if not updt:
        sys.exit("could not read updt_s from lerobot-train's log")
    # The first interval includes warm-up; use the later ones when there are several.
    pairs = list(zip(updt, data, strict=False))[1:] or list(zip(updt, data, strict=False))
    return sum(u + d for u, d in pairs) / len(pairs)


def ours(args, out: Path) -> float:
    _run(
        [
            str(Path(sys.executable).with_name("lerobot-korr-train-base")),
            *POLICY_FLAGS,
            f"--dataset.repo_id={args.repo_id}",
            f"--dataset.root={args.dataset_root}",
            f"--batch_size={args.batch_size}",
            f"--steps={args.steps}",
            f"--save_freq={args.steps}",
            f"--log_freq={max(args.steps // 4, 1)}",
            f"--torch_num_threads={args.threads}",
            f"--output_dir={out}",
        ],
        args.threads,
    )
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    # Seconds per step between the first and the last log row (excludes the first interval's warm-up).
    return (rows[-1]["wall_s"] - rows[0]["wall_s"]) / (rows[-1]["step"] - rows[0]["step"])


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--dataset_root", required=True)
    parser.add_argument("--repo_id", required=True)
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--batch_size", type=int, default=128)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--num_workers", type=int, default=0, help="lerobot-train's data loader workers")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        s_stock = stock(args, Path(tmp) / "stock")
        s_ours = ours(args, Path(tmp) / "ours")
        wall = time.perf_counter() - t0
    print(
        f"machine: {os.cpu_count()} cores; {args.threads} torch thread(s); batch {args.batch_size}; "
        f"{args.steps} steps each; U-Net [32,64,128], n_obs 2, horizon 16"
    )
    for name, sec in (
        (f"lerobot-train (num_workers={args.num_workers})", s_stock),
        ("lerobot-korr-train-base", s_ours),
    ):
        print(f"{name:36s}: {sec * 1000:7.1f} ms/step  {args.batch_size / sec:7.1f} samples/s")
    print(f"speed-up: {s_stock / s_ours:.2f}x   (benchmark wall {wall:.0f} s)")


if __name__ == "__main__":
    main()
