"""Episode economy (issue 29): env steps per winning episode with the env's `early_failure` on and off.

    python experiments/episode_economy.py run      # the base with early_failure on, on the reference seeds
    python experiments/episode_economy.py report   # both records side by side -> results/episode_economy/

The reference is a `lerobot-korr-eval` record made with early_failure off (the full cap): by default the
deterministic base's (DDIM 16 from zero noise) first chunk of the resip_vs_korr evaluation. `run` repeats
its command with `--env.early_failure=true` on the same machine kind, seeds and batch layout, so each
episode is the same until the rule trips; `report` pairs the two records episode by episode. A win lost
(won off, lost on) would mean the rule cut short an episode that could still succeed.
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from resip_vs_korr import shown  # noqa: E402 - a path as the experiments record it

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "results" / "episode_economy"
REFERENCE = REPO / "results" / "resip_vs_korr" / "eval" / "chunks" / "base_det_low_wo_500000.json"


def on_command(reference: dict[str, Any], output: Path) -> list[str]:
    """The reference record's command with early_failure on and another output file."""
    argv = shlex.split(reference["command"])
    kept = [a for a in argv[1:] if not a.startswith(("--output=", "--env.early_failure="))]
    return [sys.executable, "-m", "lerobot_korr.scripts.evaluate", *kept, "--env.early_failure=true",
            f"--output={shown(output)}"]  # fmt: skip


def summary(record: dict[str, Any]) -> dict[str, Any]:
    lengths, wins = record["episode_length"], record["episode_success"]
    cap = max(lengths)
    steps = int(sum(lengths))
    return {
        "wins": int(sum(wins)),
        "episodes": record["episodes"],
        "env_steps": steps,
        "steps_per_win": steps / max(1, sum(wins)),
        "failures_before_cap": sum(1 for n, w in zip(lengths, wins, strict=True) if not w and n < cap),
    }


def report(reference_path: Path, on_path: Path) -> str:
    from lerobot_korr.rl.evaluation import paired_comparison

    off, on = json.loads(reference_path.read_text()), json.loads(on_path.read_text())
    if on.get("early_failure") is not True or off.get("early_failure", False):
        raise ValueError(f"{on_path} must be made with early_failure on and {reference_path} with it off")
    a, b = summary(off), summary(on)
    pair = paired_comparison(off, on)
    cut = [(x, y) for x, y in zip(off["episode_length"], on["episode_length"], strict=True) if y < x]
    lines = [
        f"one_leg {off['randomness']}, disturbance {off['disturbance']}, seeds {off['seeds'][0]}-"
        f"{off['seeds'][1]}, base sampling {on.get('base_sampling')}",
        "",
        "| early_failure | wins | env steps | env steps per win | failures ended before the cap |",
        "|---|---|---|---|---|",
        f"| off | {a['wins']}/{a['episodes']} | {a['env_steps']} | {a['steps_per_win']:.0f} | "
        f"{a['failures_before_cap']} |",
        f"| on | {b['wins']}/{b['episodes']} | {b['env_steps']} | {b['steps_per_win']:.0f} | "
        f"{b['failures_before_cap']} |",
        "",
        f"Paired: won both {pair['both']}, off only {pair['only_first']} (wins the rule cost), on only "
        f"{pair['only_second']}, neither {pair['neither']}; McNemar p = {pair['mcnemar_exact_p']:.3g}.",
        f"Episodes the rule shortened: {len(cut)}; env steps saved {sum(x - y for x, y in cut)} "
        f"({1 - b['env_steps'] / a['env_steps']:.1%}).",
        "",
        f"off: `{off['command']}` ({off['git_revision']}, {off['machine']['cpu']})",
        f"on: `{on['command']}` ({on['git_revision']}, {on['machine']['cpu']})",
    ]
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("stage", choices=("run", "report"))
    parser.add_argument("--reference", type=Path, default=REFERENCE)
    args = parser.parse_args()
    RESULTS.mkdir(parents=True, exist_ok=True)
    on_path = RESULTS / f"on_{args.reference.name}"
    if args.stage == "run":
        reference = json.loads(args.reference.read_text())
        return subprocess.call(on_command(reference, on_path), cwd=REPO)
    text = report(args.reference, on_path)
    (RESULTS / "report.md").write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
