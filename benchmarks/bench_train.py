"""Throughput of `lerobot-korr-train`'s loop, in one run with one vector env:

1. rollout steps/s: the furniture vector env driven by the frozen base (batched chunk inference) plus
   the residual, exactly as training collects (`RolloutCollector`, truncation bootstrap and buffer
   writes included);
2. env-only steps/s: the same vector env, reset with the same seed, replaying the actions the rollout
   executed, with no policy: the same physics, so the difference is the policy and the collector;
3. PPO update seconds per iteration (PPO + Koopman loss over that rollout buffer);
4. whole-loop training throughput = transitions / (rollout + update) seconds, against env-only.

Target: whole-loop throughput >= 50% of env-only throughput.

With `--side-by-side` it instead measures, in one run and per base (the committed base and a paper-sized
U-Net), env-only and the rollout + PPO update loop in several ways: the old sequential loop with the
base's own sampler (DDPM 16) and torch's default threads, and the overlapped loop (`overlap=True`: two
env groups step apart while the policy decides for the other, the base's chunks in a background thread)
with that sampler and with fewer deterministic steps (DDIM 8, DPM-Solver++ 4), one torch thread; also
the sequential loop with those samplers, to tell the sampler's share from the overlap's, and the fastest
of them with the base's U-Net as a TorchScript graph (`--policy.base_runtime=torchscript`). The variants run
back to back and env-only is measured before and after them (their mean is the reference), so the load
of a shared machine hits all alike; read the ratios.

With `--processes 1 2` it instead runs the loop (rollout + PPO update, as the trainer does them) over 1
and then 2 trainer processes (gloo on 127.0.0.1, as torchrun starts them). `--num-envs`, the
`--num-workers` env processes and the cores' torch threads are split between the processes. For each
count it prints the whole-loop env steps/s, its rate per core, the update's all-reduce time as a share
of the update and the per-step synchronization (the stop poll) as a share of the rollout.

    python benchmarks/bench_train.py                              # a small diffusion base, one_leg low
    python benchmarks/bench_train.py --base-size paper            # the paper's U-Net (256, 512, 1024)
    python benchmarks/bench_train.py --base-path outputs/dp/pretrained_model --num-envs 16 --steps 200
    python benchmarks/bench_train.py --json results/bench_train.json
    python benchmarks/bench_train.py --processes 1 2 --iterations 3
    python benchmarks/bench_train.py --base-size paper --count-flops  # FLOPs per env step, no timing
    python benchmarks/bench_train.py --side-by-side --steps 120         # old and new loops, both bases

Without --base-path a randomly initialized diffusion base is built in a temp dir (weights don't change the
cost). "small": down_dims (64, 128), horizon 16, 8 inference steps; "paper": down_dims (256, 512, 1024),
horizon 32, 16 inference steps. Both execute 8-step chunks.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

BASES = {
    "small": dict(down_dims=(64, 128), horizon=16, num_inference_steps=8),
    "paper": dict(down_dims=(256, 512, 1024), horizon=32, num_inference_steps=16),
}


class RecordingEnv:
    """Passes everything to the vector env and keeps the actions it was stepped with."""

    def __init__(self, vec):
        self.vec, self.actions = vec, []

    def __getattr__(self, name):
        return getattr(self.vec, name)

    def step(self, actions):
        self.actions.append(np.array(actions, copy=True))
        return self.vec.step(actions)


def hold_action(obs: dict[str, np.ndarray]) -> np.ndarray:
    # agent_pos = tcp xyz (3), rot6d (6), velocities (6), gripper width (1); an action = pose (9) + gripper.
    agent = obs["agent_pos"]
    return np.concatenate([agent[:, :9], np.zeros((agent.shape[0], 1))], axis=1).astype(np.float32)


def run_rank(args: argparse.Namespace) -> None:
    """One trainer process of the --processes measurement (its rank is in the environment)."""
    from lerobot_korr.envs import FurnitureEnvConfig, make_vector_env
    from lerobot_korr.policy.configuration_korr import KORRConfig
    from lerobot_korr.policy.modeling_korr import KORRPolicy
    from lerobot_korr.rl.buffer import RolloutBuffer
    from lerobot_korr.rl.config import KORRTrainConfig, PPOConfig
    from lerobot_korr.rl.distributed import Distributed
    from lerobot_korr.rl.normalize import RewardNormalizer
    from lerobot_korr.rl.rollout import RolloutCollector
    from lerobot_korr.rl.update import make_optimizers, ppo_update

    dist = Distributed.from_environment(args.device, timeout_s=600)
    # Each rank gets its group of cores: for inference (the env workers wait meanwhile) and for stepping.
    cores = os.cpu_count() or 1
    torch.set_num_threads(args.torch_threads or max(1, cores // dist.world_size))
    first, n = dist.env_slice(args.num_envs)
    torch.manual_seed(0)
    env_cfg = FurnitureEnvConfig(task=args.task, randomness=args.randomness)
    policy = KORRPolicy(KORRConfig(device=args.device, base_policy_path=str(args.base_path)))
    policy.eval()
    cfg = KORRTrainConfig(
        env=env_cfg,
        policy=policy.config,
        ppo=PPOConfig(update_epochs=args.update_epochs, num_minibatches=args.num_minibatches, target_kl=None),
        num_envs=args.num_envs,
        steps_per_iteration=args.steps,
    )
    opt = make_optimizers(policy, cfg)
    dist.broadcast_parameters([*opt.actor_params, *opt.critic_params])
    generator = torch.Generator().manual_seed(0)
    dist.seed_rank(0)
    vec = make_vector_env(env_cfg, num_envs=n, num_workers=max(1, args.num_workers // dist.world_size))
    rows = []
    try:
        collector = RolloutCollector(
            vec,
            policy,
            n,
            dist.device,
            cfg.ppo.gamma,
            cfg.ppo.gae_lambda,
            RewardNormalizer(n, 0.999, 10.0, False),
        )

        def poll() -> bool:
            return dist.anyone(False, "rollout step")

        def iteration(num_steps: int) -> dict[str, float]:
            collector.reset(seed=1 + len(rows) * args.num_envs + first)
            buffer = RolloutBuffer(
                num_steps,
                n,
                policy.state_dim,
                policy.action_dim,
                device=dist.device,
                env_offset=first,
                total_envs=args.num_envs,
            )
            dist.anyone(False, "line up")  # every rank starts the clock together
            control0 = dist.comm.control_seconds
            t0 = time.perf_counter()
            collector.collect(buffer, should_stop=poll)
            t1 = time.perf_counter()
            control_s = dist.comm.control_seconds - control0
            comm0, calls0 = dist.comm.seconds, dist.comm.calls
            ppo_update(policy, buffer, opt, cfg, generator, dist=dist)
            t2 = time.perf_counter()
            return {
                "rollout_s": t1 - t0,
                "update_s": t2 - t1,
                "allreduce_s": dist.comm.seconds - comm0,
                "allreduce_calls": dist.comm.calls - calls0,
                "rollout_sync_s": control_s,
            }

        iteration(4)  # warm-up: lazy initialization, first inference, first optimizer step
        for _ in range(args.iterations):
            rows.append(iteration(args.steps))
    finally:
        vec.close()
    # The collectives alone, back to back (no compute between them, so no waiting for a slower rank): what
    # the transfer costs, as opposed to the wall time in the loop's collectives above.
    params = [*opt.actor_params, *opt.critic_params]
    floats = sum(p.numel() for p in params)
    # What `sum_gradients` sends per minibatch (7 loss terms, a flag per parameter, the gradients) and the
    # minibatch statistics before it.
    gradient_buffer = torch.zeros(7 + len(params) + floats)
    stats_buffer = torch.zeros(4, dtype=torch.float64)
    alone = {}
    for name, run_once in (
        ("gradient_allreduce_ms", lambda: dist.all_sum(gradient_buffer)),
        ("stats_allreduce_ms", lambda: dist.all_sum(stats_buffer)),
        ("control_exchange_ms", lambda: dist.anyone(False, "timing")),
    ):
        dist.anyone(False, "line up")
        t0 = time.perf_counter()
        for _ in range(50):
            run_once()
        alone[name] = 1000 * (time.perf_counter() - t0) / 50
    if dist.is_main:
        Path(args.worker_out).write_text(json.dumps({"rows": rows, "gradient_floats": floats, **alone}))
    dist.close()


def measure_processes(args: argparse.Namespace) -> None:
    """The --processes measurement: for each count, start that many ranks and collect rank 0's timings."""
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        base_path = args.base_path
        if base_path is None:
            from policy_fixtures import make_diffusion_base

            base_path = make_diffusion_base(Path(tmp) / "base", n_action_steps=8, **BASES[args.base_size])
        for processes in args.processes:
            with socket.socket() as s:
                s.bind(("127.0.0.1", 0))
                port = s.getsockname()[1]
            out = Path(tmp) / f"p{processes}.json"
            command = [sys.executable, __file__, *sys.argv[1:], "--base-path", str(base_path)]
            command += ["--worker-out", str(out)]
            procs = []
            for rank in range(processes):
                env = {**os.environ, "RANK": str(rank), "LOCAL_RANK": str(rank), "WORLD_SIZE": str(processes)}
                env.update(LOCAL_WORLD_SIZE=str(processes), MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
                procs.append(subprocess.Popen(command, env=env))
            if any(p.wait() != 0 for p in procs):
                raise SystemExit(f"a rank of the {processes}-process run failed")
            measured = json.loads(out.read_text())
            rows = measured["rows"]
            total = {k: sum(r[k] for r in rows) for k in rows[0]}
            steps = args.num_envs * args.steps * len(rows)
            loop_sps = steps / (total["rollout_s"] + total["update_s"])
            results.append(
                {
                    "processes": processes,
                    "envs_per_process": args.num_envs // processes,
                    "env_workers_per_process": max(1, args.num_workers // processes),
                    "iterations": len(rows),
                    "whole_loop_sps": loop_sps,
                    "rollout_sps": steps / total["rollout_s"],
                    "update_s_per_iteration": total["update_s"] / len(rows),
                    "allreduce_share_of_update": total["allreduce_s"] / total["update_s"],
                    "allreduce_calls_per_update": total["allreduce_calls"] / len(rows),
                    "gradient_floats": measured["gradient_floats"],
                    **{k: v for k, v in measured.items() if k.endswith("_ms")},
                    "rollout_sync_share_of_rollout": total["rollout_sync_s"] / total["rollout_s"],
                }
            )
    cores = os.cpu_count() or 1
    base = str(args.base_path) if args.base_path else f"random diffusion ({args.base_size})"
    print(
        f"{args.task} {args.randomness}, {args.num_envs} envs in all, {args.steps} steps each per iteration, "
        f"{args.update_epochs} epochs x {args.num_minibatches} minibatches, base: {base}, {cores} cores"
    )
    print("processes  envs/proc  loop env steps/s  per core  update s/it  all-reduce/update  sync/rollout")
    for r in results:
        print(
            f"{r['processes']:>9}  {r['envs_per_process']:>9}  {r['whole_loop_sps']:>16.1f}  "
            f"{r['whole_loop_sps'] / cores:>8.1f}  {r['update_s_per_iteration']:>11.2f}  "
            f"{100 * r['allreduce_share_of_update']:>16.1f}%  "
            f"{100 * r['rollout_sync_share_of_rollout']:>11.1f}%"
        )
    many = [r for r in results if r["processes"] > 1]
    if many:
        r = many[-1]
        print(
            f"all-reduces per update: {r['allreduce_calls_per_update']:.0f} (2 per minibatch + 1), the "
            f"gradient one of {r['gradient_floats']} floats ({4 * r['gradient_floats'] / 1e6:.2f} MB)"
        )
        minibatches = (r["allreduce_calls_per_update"] - 1) / 2
        transfer_s = minibatches * (r["gradient_allreduce_ms"] + r["stats_allreduce_ms"]) / 1000
        print(
            f"back to back, {r['processes']} processes: gradient all-reduce "
            f"{r['gradient_allreduce_ms']:.2f} ms, statistics all-reduce {r['stats_allreduce_ms']:.3f} ms, "
            f"control exchange (per rollout step) {r['control_exchange_ms']:.3f} ms; the update's transfers "
            f"alone: {transfer_s:.3f} s per "
            f"iteration = {100 * transfer_s / r['update_s_per_iteration']:.1f}% of its update"
        )
    if len(results) > 1:
        print(
            f"{results[-1]['processes']} processes / {results[0]['processes']}: "
            f"{results[-1]['whole_loop_sps'] / results[0]['whole_loop_sps']:.2f}x the env steps/s"
        )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"cores": cores, "base": base, "runs": results}, indent=2))


# name -> (overlapped, KORRConfig base-sampling fields (None: the base's own), torch threads (None: default),
# KORRConfig.base_runtime)
LOOPS = {
    "sequential, own sampler, default threads (old)": (False, None, None, "eager"),
    "overlapped, own sampler, 1 thread": (True, None, 1, "eager"),
    "sequential, DDIM 8, 1 thread": (False, ("DDIM", 8), 1, "eager"),
    "overlapped, DDIM 8, 1 thread": (True, ("DDIM", 8), 1, "eager"),
    "sequential, DPMSolver++ 4, 1 thread": (False, ("DPMSolver++", 4), 1, "eager"),
    "overlapped, DPMSolver++ 4, 1 thread": (True, ("DPMSolver++", 4), 1, "eager"),
    "overlapped, DPMSolver++ 4, 1 thread, TorchScript (new)": (True, ("DPMSolver++", 4), 1, "torchscript"),
}
COMMITTED_BASE = Path(__file__).resolve().parents[1] / "policies" / "dp_one_leg_low"


def replay(vec, actions: list[np.ndarray], n: int) -> float:
    """Env-only env steps/s: the vector env reset with the rollout's seed, stepped with its actions."""
    vec.reset(seed=1)
    t0 = time.perf_counter()
    for step_actions in actions:
        vec.step(step_actions)
    return n * len(actions) / (time.perf_counter() - t0)


def side_by_side(args: argparse.Namespace) -> None:
    """The --side-by-side measurement (see the module docstring)."""
    from lerobot_korr.envs import FurnitureEnvConfig, make_vector_env
    from lerobot_korr.policy.configuration_korr import KORRConfig
    from lerobot_korr.policy.modeling_korr import KORRPolicy
    from lerobot_korr.rl.buffer import RolloutBuffer
    from lerobot_korr.rl.config import KORRTrainConfig, PPOConfig
    from lerobot_korr.rl.evaluation import git_revision, machine_description
    from lerobot_korr.rl.normalize import RewardNormalizer
    from lerobot_korr.rl.rollout import RolloutCollector
    from lerobot_korr.rl.update import make_optimizers, ppo_update

    default_threads = torch.get_num_threads()
    n, steps = args.num_envs, args.steps
    env_cfg = FurnitureEnvConfig(task=args.task, randomness=args.randomness)
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        from policy_fixtures import make_diffusion_base

        bases = {
            "committed (policies/dp_one_leg_low, U-Net 64/128/256, DDPM 16)": COMMITTED_BASE,
            "paper-sized U-Net 256/512/1024 (random weights, DDPM 16)": make_diffusion_base(
                Path(tmp) / "paper", n_action_steps=8, **BASES["paper"]
            ),
        }
        sequential = make_vector_env(env_cfg, num_envs=n, num_workers=args.num_workers)
        overlapped = make_vector_env(env_cfg, num_envs=n, num_workers=args.num_workers, overlap=True)
        try:
            for vec in (sequential, overlapped):  # lazy initialization in every worker
                obs, _ = vec.reset(seed=0)
                for _ in range(5):
                    obs, *_ = vec.step(hold_action(obs))
            for base_name, base_path in bases.items():
                recorded: list[np.ndarray] = []

                env_sps: list[float] = []
                update_s = None
                results = {}
                for loop_name, (overlap, sampling, threads, runtime) in LOOPS.items():
                    fields = {"base_runtime": runtime}
                    if sampling is not None:
                        fields.update(base_noise_scheduler=sampling[0], base_num_inference_steps=sampling[1])
                    torch.set_num_threads(threads or default_threads)
                    torch.manual_seed(0)
                    policy = KORRPolicy(KORRConfig(device="cpu", base_policy_path=str(base_path), **fields))
                    policy.eval()
                    vec = overlapped if overlap else sequential
                    env = vec if overlap or recorded else RecordingEnv(vec)
                    collector = RolloutCollector(
                        env,
                        policy,
                        n,
                        "cpu",
                        0.99,
                        0.95,
                        RewardNormalizer(n, 0.999, 10.0, False),
                        overlap=overlap,
                    )
                    collector.reset(seed=1)
                    buffer = RolloutBuffer(steps, n, policy.state_dim, policy.action_dim)
                    t0 = time.perf_counter()
                    collector.collect(buffer)
                    rollout_s = time.perf_counter() - t0
                    if not recorded:
                        recorded = env.actions
                        env_sps.append(replay(sequential, recorded, n))
                        # The update does not depend on the loop: timed once, on the old loop's buffer.
                        cfg = KORRTrainConfig(
                            env=env_cfg,
                            policy=policy.config,
                            ppo=PPOConfig(
                                update_epochs=args.update_epochs,
                                num_minibatches=args.num_minibatches,
                                target_kl=None,
                            ),
                            num_envs=n,
                            steps_per_iteration=steps,
                            output_dir=Path(tmp) / "run",
                        )
                        opt = make_optimizers(policy, cfg)
                        t1 = time.perf_counter()
                        ppo_update(policy, buffer, opt, cfg, torch.Generator().manual_seed(0))
                        update_s = time.perf_counter() - t1
                    results[loop_name] = rollout_s
                    print(
                        f"  {base_name[:9]} {loop_name}: rollout {n * steps / rollout_s:.1f} env steps/s",
                        flush=True,
                    )
                torch.set_num_threads(default_threads)
                env_sps.append(replay(sequential, recorded, n))
                reference = float(np.mean(env_sps))
                for loop_name, rollout_s in results.items():
                    loop_sps = n * steps / (rollout_s + update_s)
                    rows.append(
                        {
                            "base": base_name,
                            "loop": loop_name,
                            "rollout_sps": n * steps / rollout_s,
                            "whole_loop_sps": loop_sps,
                            "env_only_sps": reference,
                            "env_only_runs_sps": env_sps,
                            "update_s_per_iteration": update_s,
                            "rollout_fraction_of_env_only": n * steps / rollout_s / reference,
                            "whole_loop_fraction_of_env_only": loop_sps / reference,
                        }
                    )
        finally:
            sequential.close()
            overlapped.close()

    print(f"# git revision: {git_revision(Path(__file__).resolve().parents[1])}")
    print(f"# machine: {machine_description()}; torch default threads {default_threads}")
    print(
        f"# {args.task} {args.randomness}, {n} envs x {steps} steps per rollout, {args.num_workers} env "
        f"worker processes; PPO update {args.update_epochs} epochs x {args.num_minibatches} minibatches; "
        "env-only: the old loop's actions replayed, before and after the variants (mean)"
    )
    for base_name in bases:
        base_rows = [r for r in rows if r["base"] == base_name]
        env_runs = ", ".join(f"{v:.0f}" for v in base_rows[0]["env_only_runs_sps"])
        print(f"\n{base_name}")
        print(
            f"  env-only: {base_rows[0]['env_only_sps']:.1f} env steps/s (runs: {env_runs}); PPO update "
            f"{base_rows[0]['update_s_per_iteration']:.2f} s/iteration"
        )
        print(f"  {'loop':<56} {'rollout/s':>9} {'% env':>6} {'whole loop/s':>12} {'% env':>6}")
        for r in base_rows:
            print(
                f"  {r['loop']:<56} {r['rollout_sps']:9.1f} {100 * r['rollout_fraction_of_env_only']:5.0f}% "
                f"{r['whole_loop_sps']:12.1f} {100 * r['whole_loop_fraction_of_env_only']:5.0f}%"
            )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(rows, indent=2))


def count_flops(args: argparse.Namespace) -> None:
    """Floating-point operations per env step of the policy (base chunk + residual), counted by torch's
    FlopCounterMode over one chunk of executed steps: the basis of the README's GPU estimate."""
    from torch.utils.flop_counter import FlopCounterMode

    from lerobot_korr.policy.configuration_korr import KORRConfig
    from lerobot_korr.policy.modeling_korr import KORRPolicy
    from lerobot_korr.rl.rollout import policy_step

    with tempfile.TemporaryDirectory() as tmp:
        base_path = args.base_path
        if base_path is None:
            from policy_fixtures import make_diffusion_base

            base_path = make_diffusion_base(Path(tmp) / "base", n_action_steps=8, **BASES[args.base_size])
        policy = KORRPolicy(KORRConfig(device="cpu", base_policy_path=str(base_path)))
        policy.eval()
        n, steps = args.num_envs, policy.n_action_steps
        batch = {"observation.state": torch.randn(n, 16), "observation.environment_state": torch.randn(n, 42)}
        policy.reset()
        with FlopCounterMode(display=False) as counter:
            for _ in range(steps):  # one base inference, then the chunk's executed steps
                policy_step(policy, batch, deterministic=False)
    base = str(args.base_path) if args.base_path else f"random diffusion ({args.base_size})"
    per_step = counter.get_total_flops() / (steps * n)
    print(f"{per_step / 1e9:.3f} GFLOP per env step ({base}, {steps}-step chunks, batch {n})")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="one_leg")
    parser.add_argument("--randomness", default="low")
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--num-workers", type=int, default=2)
    parser.add_argument("--steps", type=int, default=160, help="env steps per env in each measurement")
    parser.add_argument("--base-path", type=Path, default=None)
    parser.add_argument("--base-size", choices=sorted(BASES), default="small")
    parser.add_argument("--update-epochs", type=int, default=10)
    parser.add_argument("--num-minibatches", type=int, default=4)
    parser.add_argument("--torch-threads", type=int, default=None, help="default: torch's (one per core)")
    parser.add_argument(
        "--device", default="cpu", help="where the policy and the buffer live (cuda: the GPU path)"
    )
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument(
        "--processes",
        type=int,
        nargs="+",
        default=None,
        help="measure the loop over these trainer process counts",
    )
    parser.add_argument("--iterations", type=int, default=2, help="timed iterations per process count")
    parser.add_argument("--count-flops", action="store_true", help="print the policy's FLOPs per env step")
    parser.add_argument(
        "--side-by-side", action="store_true", help="the old and the new loops with both bases, in one run"
    )
    parser.add_argument("--worker-out", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()

    import lerobot_korr  # noqa: F401

    if args.worker_out is not None:
        return run_rank(args)
    if args.processes is not None:
        return measure_processes(args)
    if args.count_flops:
        return count_flops(args)
    if args.side_by_side:
        return side_by_side(args)
    from lerobot_korr.envs import FurnitureEnvConfig, make_vector_env
    from lerobot_korr.policy.configuration_korr import KORRConfig
    from lerobot_korr.policy.modeling_korr import KORRPolicy
    from lerobot_korr.rl.buffer import RolloutBuffer
    from lerobot_korr.rl.config import KORRTrainConfig, PPOConfig
    from lerobot_korr.rl.normalize import RewardNormalizer
    from lerobot_korr.rl.rollout import RolloutCollector
    from lerobot_korr.rl.update import make_optimizers, ppo_update

    if args.torch_threads is not None:
        torch.set_num_threads(args.torch_threads)
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        base_path = args.base_path
        if base_path is None:
            from policy_fixtures import make_diffusion_base

            base_path = make_diffusion_base(Path(tmp) / "base", n_action_steps=8, **BASES[args.base_size])
        env_cfg = FurnitureEnvConfig(task=args.task, randomness=args.randomness)
        policy = KORRPolicy(KORRConfig(device=args.device, base_policy_path=str(base_path)))
        policy.eval()
        vec = make_vector_env(env_cfg, num_envs=args.num_envs, num_workers=args.num_workers)
        try:
            n = args.num_envs
            # A short warm-up first: the first steps pay for lazy initialization.
            obs, _ = vec.reset(seed=0)
            for _ in range(5):
                obs, *_ = vec.step(hold_action(obs))

            # 1. rollout with base + residual, as the trainer collects.
            cfg = KORRTrainConfig(
                env=env_cfg,
                policy=policy.config,
                # No KL early stop: time every configured epoch (the worst case of an iteration).
                ppo=PPOConfig(
                    update_epochs=args.update_epochs, num_minibatches=args.num_minibatches, target_kl=None
                ),
                num_envs=n,
                num_workers=args.num_workers,
                steps_per_iteration=args.steps,
                output_dir=Path(tmp) / "run",
            )
            recording = RecordingEnv(vec)
            collector = RolloutCollector(
                recording,
                policy,
                n,
                args.device,
                cfg.ppo.gamma,
                cfg.ppo.gae_lambda,
                RewardNormalizer(n, 0.999, 10.0, False),
            )
            collector.reset(seed=1)
            buffer = RolloutBuffer(args.steps, n, policy.state_dim, policy.action_dim, device=args.device)
            t0 = time.perf_counter()
            collector.collect(buffer)
            rollout_s = time.perf_counter() - t0
            rollout_sps = n * args.steps / rollout_s

            # 2. env only: the same episodes' physics (same reset seed, same actions), no policy.
            vec.reset(seed=1)
            t0 = time.perf_counter()
            for actions in recording.actions:
                vec.step(actions)
            env_sps = n * args.steps / (time.perf_counter() - t0)

            # 3. the PPO update over that buffer.
            opt = make_optimizers(policy, cfg)
            t0 = time.perf_counter()
            stats = ppo_update(policy, buffer, opt, cfg, torch.Generator().manual_seed(0))
            update_s = time.perf_counter() - t0
        finally:
            vec.close()

    loop_sps = n * args.steps / (rollout_s + update_s)
    result = {
        "task": args.task,
        "num_envs": n,
        "num_workers": args.num_workers,
        "steps_per_env": args.steps,
        "base": str(args.base_path) if args.base_path else f"random diffusion ({args.base_size})",
        "env_only_sps": env_sps,
        "rollout_sps": rollout_sps,
        "update_s_per_iteration": update_s,
        "update_epochs_run": stats["ppo/epochs"],
        "whole_loop_sps": loop_sps,
        "whole_loop_fraction_of_env_only": loop_sps / env_sps,
        "target_met": loop_sps >= 0.5 * env_sps,
    }
    print(f"rollout (base+res.): {rollout_sps:8.1f} env steps/s  ({result['base']})")
    print(
        f"env-only:            {env_sps:8.1f} env steps/s  (same actions replayed; {n} envs, "
        f"{args.num_workers} processes)"
    )
    print(
        f"PPO update:          {update_s:8.2f} s/iteration  ({n * args.steps} transitions, "
        f"{stats['ppo/epochs']} epochs x {args.num_minibatches} minibatches)"
    )
    print(
        f"whole loop:          {loop_sps:8.1f} env steps/s  = {100 * loop_sps / env_sps:.0f}% of env-only "
        f"(target >= 50%: {'met' if result['target_met'] else 'NOT met'})"
    )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
