"""The frozen base's samplers on the same weights: what each costs and how far its chunk is from the
sampling ODE's fine solution, in one run.

    python benchmarks/bench_base_samplers.py                      # the committed base, 16 one_leg/low states
    python benchmarks/bench_base_samplers.py --threads 1 --repeats 9

At the first state of `--states` one_leg/low resets (seeds 500000.., those of
`experiments/base_sampling.py spread`) every mode samples the chunk from each of `--noises` starting
noises, and the first 8 positions are compared in mm with DDIM at all 100 training timesteps from the same
noise, the finest solution of the deterministic sampling ODE (it starts at t = 99; with LeRobot's
"leading" spacing DDIM at k < 100 steps starts at t = 100 - 100 // k and DPM-Solver++ lower still). DDPM
16 (the base's own sampler) adds fresh noise at every step: its distance is its sampling spread, the scale
the others are read against. "zero" is each mode from zero noise (`base_initial_noise=zero`). The chunk's
time is the median over `--repeats` calls at batch 16 and 8 (the modes interleaved, so load drift hits
all alike). Speed is only half of a choice: success on the same seeds is measured by `lerobot-korr-eval`
(results/base_sampling/).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
BASE = REPO / "policies" / "dp_one_leg_low"
# name -> (scheduler, steps, starting noise)
MODES = {
    "DDPM 16 (the base's own)": ("DDPM", 16),
    "DDIM 16": ("DDIM", 16),
    "DDIM 8": ("DDIM", 8),
    "DDIM 4": ("DDIM", 4),
    "DPMSolver++ 16": ("DPMSolver++", 16),
    "DPMSolver++ 8": ("DPMSolver++", 8),
    "DPMSolver++ 5": ("DPMSolver++", 5),
    "DPMSolver++ 4": ("DPMSolver++", 4),
    "DPMSolver++ 3": ("DPMSolver++", 3),
}
REFERENCE = ("DDIM", 100)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--base-path", type=Path, default=BASE)
    parser.add_argument("--states", type=int, default=16)
    parser.add_argument("--seed", type=int, default=500_000)
    parser.add_argument("--noises", type=int, default=4, help="starting noises per state")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    import lerobot_korr  # noqa: F401
    from lerobot_korr.envs import make_vector_env
    from lerobot_korr.envs.configs import FurnitureEnvConfig
    from lerobot_korr.policy.base import FrozenBase
    from lerobot_korr.rl.evaluation import git_revision, machine_description
    from lerobot_korr.rl.rollout import observation_to_batch

    env = make_vector_env(
        FurnitureEnvConfig(task="one_leg", randomness="low"), num_envs=args.states, num_workers=1
    )
    obs, _ = env.reset(seed=args.seed)
    env.close()
    batch = observation_to_batch(obs, "cpu")

    def make(mode: tuple[str, int]) -> FrozenBase:
        scheduler, steps = mode
        return FrozenBase(args.base_path, "cpu", steps, scheduler).eval()

    def positions(base: FrozenBase, noise: torch.Tensor) -> np.ndarray:
        torch.manual_seed(args.seed)  # DDPM's per-step noise
        with torch.no_grad():
            normalized = base.normalize(batch)
            inputs = {
                k: normalized[k].repeat(args.noises, *[1] * (normalized[k].ndim - 1)) for k in base.input_keys
            }
            chunk = base.chunk(inputs, noise)
            raw = base.unnormalize(chunk.reshape(-1, chunk.shape[-1])).reshape(chunk.shape)
        return raw[..., :3].numpy() * 1000.0  # (noises * states, 8, 3) mm

    reference_base = make(REFERENCE)
    horizon, action_dim = int(reference_base.config.horizon), reference_base.action_dim
    drawn = torch.randn(
        args.noises * args.states, horizon, action_dim, generator=torch.Generator().manual_seed(args.seed)
    )
    zero = torch.zeros_like(drawn)
    reference = {"drawn": positions(reference_base, drawn), "zero": positions(reference_base, zero)}
    bases = {name: make(mode) for name, mode in MODES.items()}
    distance = {}
    for name, base in bases.items():
        row = []
        for key, noise in (("drawn", drawn), ("zero", zero)):
            d = np.linalg.norm(positions(base, noise) - reference[key], axis=-1)  # (noises * states, 8)
            row += [float(d.mean()), float(d.max())]
        distance[name] = row

    times: dict[str, dict[int, list[float]]] = {name: {16: [], 8: []} for name in bases}
    inputs = {}
    for rows in (16, 8):
        normalized = reference_base.normalize(batch)
        pick = torch.arange(rows) % args.states
        inputs[rows] = {k: normalized[k][pick] for k in reference_base.input_keys}
    with torch.no_grad():
        for base in bases.values():  # warm-up
            base.chunk(inputs[8])
        for _ in range(args.repeats):
            for rows in (16, 8):
                for name, base in bases.items():
                    t0 = time.perf_counter()
                    base.chunk(inputs[rows])
                    times[name][rows].append(1000 * (time.perf_counter() - t0))

    print(f"# git revision: {git_revision(REPO)}")
    print(f"# machine: {machine_description()}")
    shown = args.base_path.relative_to(REPO) if args.base_path.is_relative_to(REPO) else args.base_path
    print(
        f"# base: {shown}; {args.threads} torch thread(s); first state of {args.states} one_leg/low resets "
        f"(seeds {args.seed}..{args.seed + args.states - 1})"
    )
    print(
        "# distance: 3D distance (mm) of the chunk's first 8 positions from DDIM 100's from the same "
        f"starting noise, mean and max over states, steps and ({args.noises} drawn noises per state | "
        "zero noise)"
    )
    print(
        f"{'mode':<26} {'drawn: mean':>11} {'max':>6} {'zero: mean':>10} {'max':>6} "
        f"{'chunk ms B=16':>13} {'B=8':>6}"
    )
    for name in bases:
        drawn_mean, drawn_max, zero_mean, zero_max = distance[name]
        t16, t8 = (float(np.median(times[name][rows])) for rows in (16, 8))
        print(
            f"{name:<26} {drawn_mean:11.2f} {drawn_max:6.1f} {zero_mean:10.2f} {zero_max:6.1f} "
            f"{t16:13.1f} {t8:6.1f}"
        )


if __name__ == "__main__":
    main()
