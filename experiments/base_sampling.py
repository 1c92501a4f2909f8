"""How the frozen base samples, and what each way costs it: the diagnostics of issue 29 on the committed base.

    python experiments/base_sampling.py spread   # the spread of the first 8 actions over 16 samples
    python experiments/base_sampling.py report   # success of each sampling mode, paired with DDPM's

`spread` resets one_leg/low on `--states` seeds, samples the base's chunk 16 times at each first state
under every mode and writes the std of the first 8 positions (mm, per axis and 3D). `report` reads the
`lerobot-korr-eval` records of the modes (`results/base_sampling/screen_*.json`, made by the commands in
each record) and tabulates success, its Wilson interval and the McNemar comparison with the DDPM record on
the same seeds. A deterministic mode gives the same chunk for the same observation history, so its
repeatability on the same seeds is that of the physics.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "results" / "base_sampling"
BASE = REPO / "policies" / "dp_one_leg_low"
# name -> KORRConfig base-sampling fields.
MODES: dict[str, dict[str, Any]] = {
    "ddpm16_random": {"base_noise_scheduler": "DDPM", "base_num_inference_steps": 16},
    "ddim16_zero": {
        "base_noise_scheduler": "DDIM",
        "base_num_inference_steps": 16,
        "base_initial_noise": "zero",
    },
    "ddim16_fixed": {
        "base_noise_scheduler": "DDIM",
        "base_num_inference_steps": 16,
        "base_initial_noise": "fixed",
    },
    "ddim8_zero": {
        "base_noise_scheduler": "DDIM",
        "base_num_inference_steps": 8,
        "base_initial_noise": "zero",
    },
}
SAMPLES = 16
POSITION = slice(0, 3)


def spread(states: int, seed: int) -> dict[str, Any]:
    import numpy as np
    import torch

    from lerobot_korr.envs import make_vector_env
    from lerobot_korr.envs.configs import FurnitureEnvConfig
    from lerobot_korr.policy.configuration_korr import KORRConfig
    from lerobot_korr.policy.modeling_korr import KORRPolicy
    from lerobot_korr.rl.evaluation import git_revision, machine_description
    from lerobot_korr.rl.rollout import observation_to_batch

    env = make_vector_env(
        FurnitureEnvConfig(task="one_leg", randomness="low"), num_envs=states, num_workers=1
    )
    obs, _ = env.reset(seed=seed)
    env.close()
    batch = observation_to_batch(obs, "cpu")
    rows: dict[str, Any] = {}
    for name, fields in MODES.items():
        policy = KORRPolicy(KORRConfig(base_policy_path=str(BASE), device="cpu", **fields)).eval()
        normalized = policy.frozen_base.normalize(batch)
        torch.manual_seed(seed)
        with torch.no_grad():
            chunks = torch.stack([policy.frozen_base.chunk(normalized) for _ in range(SAMPLES)])
            raw = policy.unnormalize_action(chunks.reshape(-1, chunks.shape[-1])).reshape(chunks.shape)
        positions = raw[..., POSITION].numpy() * 1000.0  # (samples, states, steps, 3) in mm
        std = positions.std(axis=0)  # over the samples: (states, steps, 3)
        rows[name] = {
            "fields": fields,
            "std_mm_per_axis": [round(float(v), 3) for v in std.mean(axis=(0, 1))],
            "std_mm_3d": round(float(np.sqrt((std**2).sum(-1)).mean()), 3),
        }
        print(f"{name}: 3D std of the first 8 positions over {SAMPLES} samples {rows[name]['std_mm_3d']} mm")
    return {
        "what": f"std over {SAMPLES} base samples of the first 8 chunk positions at the first state of "
        f"{states} one_leg/low resets (seeds {seed}..{seed + states - 1}), mean over states and steps",
        "modes": rows,
        "command": shlex.join(["python", "experiments/base_sampling.py", *sys.argv[1:]]),
        "git_revision": git_revision(REPO),
        "machine": machine_description(),
    }


def report(reference: str = "ddpm16_random") -> str:
    from lerobot_korr.rl.evaluation import paired_comparison, wilson_interval

    records = {p.name: json.loads(p.read_text()) for p in sorted(RESULTS.glob("screen_*.json"))}
    refs = [r for n, r in records.items() if reference in n]
    lines = [
        "| mode (scheduler, steps, starting noise) | success | 95 % CI "
        "| paired with DDPM 16 (both / only this / only DDPM / p) | env steps | machine |",
        "|---|---|---|---|---|---|",
    ]
    for record in records.values():
        low, high = wilson_interval(record["successes"], record["episodes"])
        sampling = record.get("base_sampling", {})
        mode = (
            f"{sampling.get('base_noise_scheduler')}, {sampling.get('base_num_inference_steps')}, "
            f"{sampling.get('base_initial_noise')}"
        )
        paired = "—"
        ref = next((r for r in refs if r["seeds"] == record["seeds"] and r is not record), None)
        if ref is not None:
            c = paired_comparison(record, ref)
            paired = f"{c['both']} / {c['only_first']} / {c['only_second']} / {c['mcnemar_exact_p']:.3g}"
        lines.append(
            f"| {mode} | {record['successes']}/{record['episodes']} = {record['success']:.1%} | "
            f"{low:.1%}–{high:.1%} | {paired} | {record['env_steps']} | {record['machine']['cpu']} |"
        )
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="stage", required=True)
    s = sub.add_parser("spread")
    s.add_argument("--states", type=int, default=16)
    s.add_argument("--seed", type=int, default=500_000)
    sub.add_parser("report")
    args = parser.parse_args()
    RESULTS.mkdir(parents=True, exist_ok=True)
    if args.stage == "spread":
        out = RESULTS / "spread.json"
        out.write_text(json.dumps(spread(args.states, args.seed), indent=2) + "\n")
        print(f"wrote {out}")
    else:
        table = report()
        (RESULTS / "table.md").write_text(
            "The committed base's sampling modes at one_leg/low w/o (`python experiments/base_sampling.py "
            "report`; each record holds its command, revision and machine).\n\n" + table + "\n"
        )
        print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
