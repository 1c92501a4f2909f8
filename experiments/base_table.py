"""The base's success table of issue 8: low w/o on 200 episodes, low w/, med w/o and w/, high w/o and w/
on 100 each, on seeds 200,000+ (no training, demo or checkpoint selection used them: demos are 1000+,
checkpoints were compared on 100,000+).

    python experiments/base_table.py run       # evaluates what is missing, chunk by chunk
    python experiments/base_table.py report    # results/base_dp_one_leg_low/table.md and summary.json

Each chunk of `--chunk` episodes is one `lerobot-korr-eval` record under results/base_dp_one_leg_low/,
so an interrupted evaluation loses at most one chunk and `run` continues where it stopped. The chunks
belong to one policy: `run` records the policy's fingerprint (its config.json and weights) beside them
and refuses to add chunks of a changed policy to them.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
SEED = 200_000
# (randomness, disturbance, episodes)
SETTINGS = [
    ("low", False, 200),
    ("low", True, 100),
    ("med", False, 100),
    ("med", True, 100),
    ("high", False, 100),
    ("high", True, 100),
]
PAPER_DP = {"low": 47.97, "med": 23.93, "high": 4.39}


def chunk_path(out: Path, randomness: str, disturbed: bool, start: int) -> Path:
    return out / f"{randomness}_{'w' if disturbed else 'wo'}_{start}.json"


FINGERPRINT = "policy_fingerprint.json"


def check_fingerprint(policy: str, out: Path) -> None:
    """Record the policy the chunks in `out` measure, or refuse a different one."""
    from lerobot_korr.rl.evaluation import recorded_fingerprint

    folder = Path(policy) if Path(policy).is_absolute() else REPO / policy
    now, saved = recorded_fingerprint(out / FINGERPRINT, folder, policy)
    if saved["sha256"] != now:
        chunks = list(out.glob("*_w*_*.json"))
        raise SystemExit(
            f"{out} holds chunks of another policy ({saved['policy']}, sha256 {saved['sha256'][:12]}); "
            f"{policy} is now {now[:12]}. Move those {len(chunks)} chunks and {FINGERPRINT} "
            "away (or pass another --out) before measuring the new one."
        )


def run(policy: str, out: Path, chunk: int, settings: list[tuple[str, bool, int]]) -> None:
    check_fingerprint(policy, out)
    for randomness, disturbed, episodes in settings:
        for start in range(SEED, SEED + episodes, chunk):
            path = chunk_path(out, randomness, disturbed, start)
            n = min(chunk, SEED + episodes - start)
            if path.exists():
                continue
            command = [
                str(BIN / "lerobot-korr-eval"),
                f"--policy.path={policy}",
                "--env.task=one_leg",
                f"--env.randomness={randomness}",
                f"--env.disturbance={'true' if disturbed else 'false'}",
                f"--seed={start}",
                f"--n_episodes={n}",
                "--num_envs=8",
                "--torch_num_threads=1",
                f"--output={path.relative_to(REPO) if path.is_relative_to(REPO) else path}",
            ]
            print("+", " ".join(command), flush=True)
            if subprocess.run(command, cwd=REPO).returncode != 0:
                sys.exit(1)


def report(out: Path) -> str:
    from lerobot_korr.rl.evaluation import wilson_interval, write_json_record

    rows, summary = [], []
    for randomness, disturbed, episodes in SETTINGS:
        records = [
            json.loads(p.read_text())
            for p in sorted(out.glob(f"{randomness}_{'w' if disturbed else 'wo'}_*.json"))
        ]
        n = sum(r["episodes"] for r in records)
        k = sum(r["successes"] for r in records)
        label = f"{randomness} {'w/' if disturbed else 'w/o'}"
        if n == 0:
            rows.append(
                f"| {label} | — | 0 of {episodes} | {PAPER_DP[randomness] if not disturbed else '—'} |"
            )
            continue
        lo, hi = wilson_interval(k, n)
        seeds = sorted(s for r in records for s in range(r["seeds"][0], r["seeds"][1] + 1))
        summary.append(
            {
                "randomness": randomness,
                "disturbance": disturbed,
                "successes": k,
                "episodes": n,
                "planned_episodes": episodes,
                "success": k / n,
                "ci95": [lo, hi],
                "seeds": [seeds[0], seeds[-1]],
                "policy": records[0]["policy"],
                "git_revisions": sorted({r["git_revision"] for r in records}),
                "commands": [r["command"] for r in records],
            }
        )
        paper = PAPER_DP[randomness] if not disturbed else "—"
        rows.append(
            f"| {label} | {100 * k / n:.1f} [{100 * lo:.1f}, {100 * hi:.1f}] | {n} of {episodes} | {paper} |"
        )
    table = "\n".join(
        [
            "# The committed base (policies/dp_one_leg_low) on one_leg",
            "",
            f"Success % [95 % Wilson CI], seeds {SEED}+; the paper's DP (1024 rollouts, w/o disturbance)",
            "beside it.",
            "",
            "| setting | success | episodes (done of planned) | paper DP |",
            "|---|---|---|---|",
            *rows,
        ]
    )
    (out / "table.md").write_text(table + "\n")
    write_json_record(out / "summary.json", {"settings": summary})
    return table


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("stage", choices=["run", "report"])
    parser.add_argument("--policy", default="policies/dp_one_leg_low")
    parser.add_argument("--out", type=Path, default=REPO / "results" / "base_dp_one_leg_low")
    parser.add_argument("--chunk", type=int, default=24)
    parser.add_argument("--only", default=None, help="one setting, e.g. low_wo")
    args = parser.parse_args()
    settings = [s for s in SETTINGS if args.only in (None, f"{s[0]}_{'w' if s[1] else 'wo'}")]
    if args.stage == "run":
        args.out.mkdir(parents=True, exist_ok=True)
        run(args.policy, args.out, args.chunk, settings)
    print(report(args.out))


if __name__ == "__main__":
    main()
