"""Per-step `select_action` latency of a `korr` policy against its base policy alone, in one run.

Both go through their full LeRobot inference path (pre-processor -> select_action -> post-processor), with
the same observations, batch 1 and batch 16 by default. Each timed sample is one full chunk (one base
inference plus n_action_steps - 1 queue pops), and base and korr chunks alternate so that load from other
processes hits both alike. The headline is the measured amortized per-step time of each, side by side:
the median over chunks of (chunk time / n_action_steps), and korr's overhead as the ratio of the two
medians; the minimum over chunks and the median queue-pop step of each are printed below it. The target
is checked on the headline: korr adds at most 10% to the base's amortized per-step time.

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
    parser.add_argument("--chunks", type=int, default=12, help="timed chunks per policy (interleaved)")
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
            f"{'batch':>5} | {'per step':>19} | {'base ms':>8} | {'korr ms':>8} | {'added ms':>8} | "
            f"{'overhead':>8}"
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
            statistics_rows = {
                "amortized, median": (statistics.median(base_amortized), statistics.median(korr_amortized)),
                "amortized, min": (min(base_amortized), min(korr_amortized)),
            }
            if base_pops:
                # The steps between chunk inferences: korr's own per-step work (state vector, dynamics,
                # actor, unnormalize) on top of the base's queue pop.
                statistics_rows["queue pop, median"] = (
                    statistics.median(base_pops),
                    statistics.median(korr_pops),
                )
            row: dict = {}
            for name, (base_s, korr_s) in statistics_rows.items():
                row[name] = {
                    "base_ms_per_step": 1000 * base_s,
                    "korr_ms_per_step": 1000 * korr_s,
                    "added_ms_per_step": 1000 * (korr_s - base_s),
                    # A pop alone is no per-step cost of the base, so no overhead is made of it.
                    "overhead_fraction": None if name.startswith("queue") else korr_s / base_s - 1.0,
                }
            row["meets_10pct_target"] = row["amortized, median"]["overhead_fraction"] <= 0.10
            results["batches"][str(batch)] = row
            for name in statistics_rows:
                r = row[name]
                overhead = "" if r["overhead_fraction"] is None else f"{100 * r['overhead_fraction']:>7.1f}%"
                print(
                    f"{batch:>5} | {name:>19} | {r['base_ms_per_step']:>8.3f} | "
                    f"{r['korr_ms_per_step']:>8.3f} | {r['added_ms_per_step']:>8.3f} | {overhead:>8}"
                )
        for batch, row in results["batches"].items():
            r = row["amortized, median"]
            verdict = "met" if row["meets_10pct_target"] else "NOT met"
            print(
                f"batch {batch}: korr {r['korr_ms_per_step']:.2f} ms per step against its base's "
                f"{r['base_ms_per_step']:.2f} ms ({100 * r['overhead_fraction']:+.1f}%; "
                f"target <= +10%: {verdict})"
            )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
