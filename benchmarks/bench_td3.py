"""What the off-policy learner (`lerobot-korr-train --algorithm=td3`) costs per env step, update beside
rollout, to size its critic (width, heads) and its update-to-data ratio for a 2-core machine.

1. rollout: ms per env transition of TD3's collection (`OffPolicyCollector`: the frozen base, the tanh
   residual, exploration noise, the replay writes) on the furniture vector env with the committed base
   (`policies/dp_one_leg_low`), no updates;
2. update: ms per TD3 update (a batch from the replay, n-step targets, the Q ensemble and its target, the
   actor every `actor_update_interval`-th update, the Koopman loss and its optimizer step), for each
   critic width x heads x batch size in the grid, with the policy's paper-sized Koopman residual;
3. per env step at each UTD ratio: updates per transition x the update's ms, beside the rollout's ms.

`--dynamics` / `--koopman-operator` pick the policy's dynamics: the stable Koopman operator computes the
spectral norm of its 256 x 256 matrix at every forward, which a TD3 update does up to three times.

    python benchmarks/bench_td3.py                                  # the grid, 1 torch thread
    python benchmarks/bench_td3.py --torch-threads 2 --out results/bench_td3_2core.txt

`--out` appends the printed block (with the git revision, the machine and its load average: the numbers
are only comparable on a quiet machine) to a results file.
"""

from __future__ import annotations

import argparse
import io
import os
import sys
import tempfile
import time
from contextlib import redirect_stdout
from pathlib import Path
from types import SimpleNamespace

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))
COMMITTED_BASE = REPO / "policies" / "dp_one_leg_low"


def policy_config(args: argparse.Namespace, base: Path):
    from lerobot_korr.policy.configuration_korr import KORRConfig

    return KORRConfig(
        device="cpu",
        base_policy_path=str(base),
        residual_squash="tanh",
        dynamics=args.dynamics,
        koopman_operator=args.koopman_operator,
    )


def _config(args: argparse.Namespace, width: int, heads: int, batch: int, base: Path):
    from lerobot_korr.envs import FurnitureEnvConfig
    from lerobot_korr.rl.config import KORRTrainConfig, TD3Config

    cfg = KORRTrainConfig(
        env=FurnitureEnvConfig(task=args.task, randomness=args.randomness),
        policy=policy_config(args, base),
        algorithm="td3",
        td3=TD3Config(
            critic_hidden_size=width,
            num_critics=heads,
            target_min_critics=min(2, heads),
            batch_size=batch,
            learning_starts=0,
            critic_warmup_updates=0,
            lr_actor=1e-4,
        ),
        num_envs=args.num_envs,
        num_workers=args.num_workers,
        steps_per_iteration=args.rollout_steps,
        output_dir=Path(tempfile.gettempdir()) / "bench_td3_unused",
    )
    cfg.validate()
    return cfg


def _learner(cfg, policy):
    """A TD3 learner around `policy` with the few trainer attributes it reads."""
    from lerobot_korr.rl.algorithms.td3 import TD3Algorithm
    from lerobot_korr.rl.distributed import SINGLE_PROCESS

    trainer = SimpleNamespace(
        cfg=cfg,
        policy=policy,
        dist=SINGLE_PROCESS,
        device=torch.device("cpu"),
        num_envs=cfg.num_envs,
        env_offset=0,
        generator=torch.Generator().manual_seed(0),
        iteration=0,
        env_steps=0,
        reset_seed=lambda iteration: cfg.seed + iteration * cfg.num_envs,
        stop_requested=lambda: False,
    )
    learner = TD3Algorithm(trainer)  # type: ignore[arg-type]
    learner.build()
    return learner, trainer


def measure_rollout(args: argparse.Namespace, policy, base: Path) -> float:
    """ms per env transition of TD3's collection (no updates: learning never starts)."""
    from lerobot_korr.envs import make_vector_env

    cfg = _config(args, 32, 2, 32, base)
    cfg.td3.learning_starts = 10**12
    learner, _ = _learner(cfg, policy)
    vec = make_vector_env(cfg.env, num_envs=cfg.num_envs, num_workers=cfg.num_workers)
    try:
        learner.start(vec)
        learner.iteration(lambda n: None)  # warm-up: worker start, the base's first chunks
        row = learner.iteration(lambda n: None)
    finally:
        vec.close()
    return 1000 * row["rollout_s"] / (cfg.num_envs * cfg.steps_per_iteration)


def measure_update(args: argparse.Namespace, policy, base: Path, width: int, heads: int, batch: int) -> float:
    """ms per TD3 update on a replay of random transitions."""
    cfg = _config(args, width, heads, batch, base)
    learner, _ = _learner(cfg, policy)
    g = torch.Generator().manual_seed(1)
    rows, n = 2000, cfg.num_envs
    s, a = learner.state_dim, learner.action_dim

    def rand(*shape):
        return torch.randn(*shape, generator=g)

    learner.replay.add_rows(
        x=rand(rows, n, s),
        a_base=rand(rows, n, a),
        a_exe=rand(rows, n, a),
        reward=(torch.rand(rows, n, generator=g) < 0.01).float(),
        x_next=rand(rows, n, s),
        a_base_next=rand(rows, n, a),
        terminal=torch.rand(rows, n, generator=g) < 0.01,
        ended=torch.rand(rows, n, generator=g) < 0.02,
    )
    from lerobot.rl.data_sources import OnlineOfflineMixer

    learner.mixer = OnlineOfflineMixer(learner.replay, None, 1.0)  # type: ignore[arg-type]
    for _ in range(args.warmup_updates):
        learner._update(env_steps=10**6)
    t0 = time.perf_counter()
    for _ in range(args.updates):
        learner._update(env_steps=10**6)
    return 1000 * (time.perf_counter() - t0) / args.updates


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--task", default="one_leg")
    parser.add_argument("--randomness", default="low")
    parser.add_argument("--base-path", type=Path, default=COMMITTED_BASE)
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--num-workers", type=int, default=2)
    parser.add_argument("--rollout-steps", type=int, default=40, help="vector-env steps per measurement")
    parser.add_argument("--widths", type=int, nargs="+", default=[256, 512, 1024])
    parser.add_argument("--heads", type=int, nargs="+", default=[2, 10])
    parser.add_argument("--batches", type=int, nargs="+", default=[256])
    parser.add_argument("--updates", type=int, default=40, help="timed updates per configuration")
    parser.add_argument("--warmup-updates", type=int, default=5)
    parser.add_argument("--utd", type=float, nargs="+", default=[0.25, 0.5, 1.0, 4.0])
    parser.add_argument("--torch-threads", type=int, default=1)
    parser.add_argument("--dynamics", default="koopman", choices=["koopman", "mlp", "none"])
    parser.add_argument("--koopman-operator", default="stable", choices=["stable", "free"])
    parser.add_argument("--skip-rollout", action="store_true")
    parser.add_argument("--out", type=Path, default=None, help="append the results block to this file")
    args = parser.parse_args()

    import lerobot_korr  # noqa: F401
    from lerobot_korr.policy.modeling_korr import KORRPolicy
    from lerobot_korr.rl.evaluation import git_revision, machine_description

    torch.set_num_threads(args.torch_threads)
    torch.manual_seed(0)
    policy = KORRPolicy(policy_config(args, args.base_path))
    policy.eval()

    out = io.StringIO()
    with redirect_stdout(out):
        machine = machine_description()
        print(f"# git revision: {git_revision(REPO)}")
        print(f"# machine: {machine['cpu']}, {machine['cores']} cores; load average {os.getloadavg()[0]:.1f}")
        print(f"# date: {time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())}")
        print(f"# command: .venv/bin/python benchmarks/bench_td3.py {' '.join(sys.argv[1:])}")
        print(
            f"# torch threads {args.torch_threads}; policy: korr, dynamics {args.dynamics}"
            + (f" ({args.koopman_operator} A, lift 256)" if args.dynamics == "koopman" else "")
            + f", actor 256x2; base {args.base_path.name}"
        )
    sys.stdout.write(out.getvalue())
    lines = [out.getvalue()]

    def emit(text: str) -> None:
        print(text, flush=True)
        lines.append(text + "\n")

    rollout_ms = None
    if not args.skip_rollout:
        rollout_ms = measure_rollout(args, policy, args.base_path)
        emit(
            f"rollout: {rollout_ms:.2f} ms per env transition ({1000 / rollout_ms:.0f} env steps/s; "
            f"{args.num_envs} envs, {args.num_workers} env workers, {args.rollout_steps} steps)"
        )
    utd_header = "  ".join(f"UTD {u:g}: ms/step (x rollout)" for u in args.utd)
    emit(f"{'width':>5} {'heads':>5} {'batch':>5} {'ms/update':>9}   {utd_header}")
    for batch in args.batches:
        for heads in args.heads:
            for width in args.widths:
                ms = measure_update(args, policy, args.base_path, width, heads, batch)
                cells = []
                for u in args.utd:
                    per_step = u * ms
                    ratio = f" ({per_step / rollout_ms:4.1f}x)" if rollout_ms else ""
                    cells.append(f"{per_step:>21.2f}{ratio}")
                emit(f"{width:>5} {heads:>5} {batch:>5} {ms:>9.2f}   " + "  ".join(cells))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        with open(args.out, "a") as f:
            f.write("".join(lines) + "\n")


if __name__ == "__main__":
    main()
