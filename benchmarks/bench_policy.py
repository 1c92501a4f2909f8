"""Per-step `select_action` latency of a `korr` policy against its base policy alone, in one run.

Both go through their full LeRobot inference path (pre-processor -> select_action -> post-processor), with
the same observations, batch 1 and batch 16 by default. The per-step cost is amortized over whole chunks
(each timed sample is one full chunk: one base inference plus n_action_steps - 1 queue pops), and base and
korr chunks alternate so that load from other processes hits both alike. Three estimates are printed:
the median and the minimum over chunks of the amortized per-step cost of each, and "per-step added": the
difference of the median queue-pop steps (korr's extra work is the same on every step and its chunk
inference is the base's own call), relative to the base's amortized cost. The target is checked on the
last, which is the least disturbed by other load: korr adds at most 10% to the base's per-step cost.

    python benchmarks/bench_policy.py                       # a paper-sized diffusion base (Table 5)
    python benchmarks/bench_policy.py --base-path outputs/dp/pretrained_model --batch-sizes 1 16
    python benchmarks/bench_policy.py --json results/bench_policy.json
    python benchmarks/bench_policy.py --threads 1   # on a shared CPU: multi-threaded small ops stall
                                                    # when other processes hold the cores

Without --base-path a randomly initialized diffusion base with the paper's architecture is built in a
temp dir (weights don't change the cost): U-Net down_dims (256, 512, 1024), horizon 32, 8 executed
steps, 16 inference steps, observation.state (16) + observation.environment_state (42) -> action (10).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def build_paper_base(directory: Path, num_inference_steps: int) -> Path:
    from policy_fixtures import make_diffusion_base

    return make_diffusion_base(
        directory,
        horizon=32,
        n_action_steps=8,
        n_obs_steps=1,
        down_dims=(256, 512, 1024),
        num_inference_steps=num_inference_steps,
    )


def observation(batch: int, step: int, state_dims: dict[str, int]) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(step)
    return {key: torch.randn(batch, dim, generator=g) for key, dim in state_dims.items()}


def time_chunk(step_fn, observations: list[dict[str, torch.Tensor]]) -> list[float]:
    """Seconds of each step of one chunk (step 0 runs the base's chunk inference, the rest pop the queue)."""
    times = []
    for obs in observations:
        start = time.perf_counter()
        step_fn(obs)
        times.append(time.perf_counter() - start)
    return times


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--base-path", type=str, default=None, help="a LeRobot diffusion checkpoint directory"
    )
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 16])
    parser.add_argument("--chunks", type=int, default=6, help="timed chunks per policy (interleaved)")
    parser.add_argument("--warmup-chunks", type=int, default=1, help="untimed chunks per batch size")
    parser.add_argument("--num-inference-steps", type=int, default=16, help="for the built base")
    parser.add_argument("--dynamics", default="koopman", choices=["koopman", "none", "mlp"])
    parser.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    from lerobot.configs import FeatureType, PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    from lerobot_korr.policy.configuration_korr import KORRConfig
    from lerobot_korr.policy.modeling_korr import KORRPolicy
    from lerobot_korr.policy.processor_korr import make_korr_pre_post_processors

    with tempfile.TemporaryDirectory() as tmp:
        base_path = (
            Path(args.base_path)
            if args.base_path
            else build_paper_base(Path(tmp) / "dp", args.num_inference_steps)
        )
        base_cfg = PreTrainedConfig.from_pretrained(base_path)
        base_cfg.device = args.device
        base = get_policy_class(base_cfg.type).from_pretrained(base_path, config=base_cfg)
        base_pre, base_post = make_pre_post_processors(
            base_cfg,
            pretrained_path=str(base_path),
            preprocessor_overrides={"device_processor": {"device": args.device}},
        )
        korr = KORRPolicy(
            KORRConfig(base_policy_path=str(base_path), device=args.device, dynamics=args.dynamics)
        )
        korr.eval()
        korr_pre, korr_post = make_korr_pre_post_processors(korr.config)
        state_dims = {
            k: ft.shape[0]
            for k, ft in base_cfg.input_features.items()
            if ft.type in (FeatureType.STATE, FeatureType.ENV)
        }

        @torch.no_grad()
        def base_step(obs):
            return base_post(base.select_action(base_pre(obs)))

        @torch.no_grad()
        def korr_step(obs):
            return korr_post(korr.select_action(korr_pre(obs)))

        results = {
            "base_path": str(args.base_path or "paper-sized random diffusion base"),
            "base": {
                "type": base_cfg.type,
                "n_action_steps": int(base_cfg.n_action_steps),
                "num_inference_steps": getattr(base_cfg, "num_inference_steps", None),
            },
            "korr_dynamics": args.dynamics,
            "device": args.device,
            "threads": torch.get_num_threads(),
            "chunks_timed": args.chunks,
            "batches": {},
        }
        print(
            f"base: {base_cfg.type}, {base_cfg.n_action_steps}-step chunks, "
            f"{getattr(base_cfg, 'num_inference_steps', '?')} inference steps; "
            f"korr dynamics={args.dynamics}; "
            f"device={args.device}, threads={torch.get_num_threads()}; {args.chunks} chunks each, interleaved"
        )
        print(
            f"{'batch':>5} | {'estimate':>14} | {'base ms/step':>12} | {'korr ms/step':>12} | "
            f"{'added ms':>8} | {'overhead':>8}"
        )
        n_exec = int(base_cfg.n_action_steps)
        # Warm both paths up at every batch size first (allocator, kernel selection, first-call costs).
        for batch in args.batch_sizes:
            observations = [observation(batch, step, state_dims) for step in range(n_exec)]
            base.reset()
            korr.reset()
            for _ in range(args.warmup_chunks):
                time_chunk(base_step, observations)
                time_chunk(korr_step, observations)
        for batch in args.batch_sizes:
            observations = [observation(batch, step, state_dims) for step in range(n_exec)]
            # Alternate chunk by chunk so that load from other processes hits both alike; both refill
            # their queues every n_action_steps steps.
            base.reset()
            korr.reset()
            base_chunks, korr_chunks = [], []
            for _ in range(args.chunks):
                base_chunks.append(time_chunk(base_step, observations))
                korr_chunks.append(time_chunk(korr_step, observations))
            base_amortized = [sum(c) / n_exec for c in base_chunks]
            korr_amortized = [sum(c) / n_exec for c in korr_chunks]
            base_pops = [t for c in base_chunks for t in c[1:]]
            korr_pops = [t for c in korr_chunks for t in c[1:]]
            row: dict = {}
            for name, reduce in (("chunk median", statistics.median), ("chunk min", min)):
                base_ms, korr_ms = 1000 * reduce(base_amortized), 1000 * reduce(korr_amortized)
                row[name] = {
                    "base_ms_per_step": base_ms,
                    "korr_ms_per_step": korr_ms,
                    "added_ms_per_step": korr_ms - base_ms,
                    "overhead_fraction": (korr_ms - base_ms) / base_ms,
                }
            # korr's extra work (state vector, dynamics, actor, unnormalize) is the same on every step, and
            # its chunk inference is the base's own call, so the added cost is best measured on the short
            # queue-pop steps (many samples, little noise) and related to the base's amortized cost.
            base_ms = 1000 * min(base_amortized)
            added_ms = (
                1000 * (statistics.median(korr_pops) - statistics.median(base_pops)) if base_pops else 0.0
            )
            row["per-step added"] = {
                "base_ms_per_step": base_ms,
                "korr_ms_per_step": base_ms + added_ms,
                "added_ms_per_step": added_ms,
                "overhead_fraction": added_ms / base_ms,
                "base_pop_ms_median": 1000 * statistics.median(base_pops) if base_pops else None,
                "korr_pop_ms_median": 1000 * statistics.median(korr_pops) if korr_pops else None,
            }
            row["meets_10pct_target"] = row["per-step added"]["overhead_fraction"] <= 0.10
            results["batches"][str(batch)] = row
            for name in ("chunk median", "chunk min", "per-step added"):
                r = row[name]
                print(
                    f"{batch:>5} | {name:>14} | {r['base_ms_per_step']:>12.3f} | "
                    f"{r['korr_ms_per_step']:>12.3f} | "
                    f"{r['added_ms_per_step']:>8.3f} | {100 * r['overhead_fraction']:>7.1f}%"
                )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
