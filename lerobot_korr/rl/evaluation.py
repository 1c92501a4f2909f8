"""Success rates with confidence intervals, and the provenance that makes a number checkable."""

from __future__ import annotations

import math
import os
import platform
import subprocess
from collections import Counter
from pathlib import Path
from typing import Any


def wilson_interval(successes: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """The Wilson score interval for a binomial proportion (95 % by default).

    Unlike the normal approximation it stays inside [0, 1] and is honest at 0 or n successes, which
    is where a weak base or a strong residual sits.
    """
    if n <= 0:
        raise ValueError(f"a confidence interval needs at least one episode, got {n}")
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be within 0..{n}, got {successes}")
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


# Run outputs that are committed as they grow (a run's metrics, records): a change there is not a change
# of the code that produced a number.
OUTPUT_DIRS = ("runs", "results")


def git_revision(path: Path | str = ".") -> str:
    """The checkout's commit, with `+dirty` when tracked files other than the outputs under `runs/` and
    `results/` differ from it; `unknown` outside git."""

    def git(*args: str) -> str:
        out = subprocess.run(["git", "-C", str(path), *args], capture_output=True, text=True, check=True)
        return out.stdout.strip()

    try:
        rev = git("rev-parse", "--short", "HEAD")
        excluded = [f":(top,exclude){name}" for name in OUTPUT_DIRS]
        dirty = git("status", "--porcelain", "--untracked-files=no", "--", ":(top)", *excluded)
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return rev + ("+dirty" if dirty else "")


def policy_fingerprint(folder: Path | str) -> str:
    """sha256 of a local policy folder's config.json and model.safetensors: which policy a record measured
    (records of one policy can then be pooled, and records of a changed one refused)."""
    import hashlib

    folder = Path(folder)
    digest = hashlib.sha256()
    for name in ("config.json", "model.safetensors"):
        file = folder / name
        if not file.is_file():
            raise FileNotFoundError(f"{file} is missing: a fingerprint needs a local policy folder")
        digest.update(name.encode())
        digest.update(file.read_bytes())
    return digest.hexdigest()


def recorded_fingerprint(record: Path | str, folder: Path | str, label: str) -> tuple[str, dict[str, Any]]:
    """(the fingerprint of the policy in `folder` now, the record of the policy that `record` names). The
    first call writes `record`, naming `label`; compare the two to refuse adding to another policy's
    records."""
    import json

    now = policy_fingerprint(folder)
    record = Path(record)
    if not record.exists():
        write_json_record(record, {"policy": label, "sha256": now})
    return now, json.loads(record.read_text())


EPISODE_FIELDS = ("episode_success", "episode_length", "episode_return")


def pooled_record(records: list[dict[str, Any]]) -> dict[str, Any]:
    """`lerobot-korr-eval` records of one policy and setting on consecutive seed ranges, as one record: the
    episodes in seed order, the success and its Wilson interval over all of them, every command and
    every distinct machine."""
    if not records:
        raise ValueError("pooling needs at least one record")
    records = sorted(records, key=lambda r: r["seeds"][0])
    for before, after in zip(records, records[1:], strict=False):
        if after["seeds"][0] != before["seeds"][1] + 1:
            raise ValueError(f"records do not cover consecutive seeds: {before['seeds']}, {after['seeds']}")
    keys = ("policy", "task", "randomness", "disturbance")
    for key in keys:
        if len({r[key] for r in records}) > 1:
            raise ValueError(f"records differ in {key}: {sorted({str(r[key]) for r in records})}")
    n = sum(r["episodes"] for r in records)
    k = sum(r["successes"] for r in records)
    low, high = wilson_interval(k, n)
    machines = [r["machine"] for r in records]
    return {
        **{key: records[0][key] for key in keys},
        "success": k / n,
        "ci95": [low, high],
        "successes": k,
        "episodes": n,
        "seeds": [records[0]["seeds"][0], records[-1]["seeds"][1]],
        "env_steps": sum(r["env_steps"] for r in records),
        "wall_s": round(sum(r["wall_s"] for r in records), 1),
        "commands": [r["command"] for r in records],
        "git_revisions": sorted({r["git_revision"] for r in records}),
        # Chunks of one setting can run on different machines across sessions; the summed wall time
        # is theirs together.
        "machines": [m for i, m in enumerate(machines) if m not in machines[:i]],
        **{name: [v for r in records for v in r[name]] for name in EPISODE_FIELDS},
    }


def paired_comparison(first: dict[str, Any], second: dict[str, Any]) -> dict[str, Any]:
    """Two policies' records on the same episodes (task, setting and seeds), compared episode by episode:
    the counts of episodes won by both, by one only and by neither, and the exact two-sided McNemar p-value
    (a binomial test on the episodes only one of them won). Pairing the seeds makes a difference of a few
    episodes testable where the two Wilson intervals overlap."""
    for key in ("task", "randomness", "disturbance", "seeds"):
        if first[key] != second[key]:
            raise ValueError(
                f"a paired comparison needs the same episodes; the records differ in {key}: "
                f"{first[key]} vs {second[key]}"
            )
    a, b = first["episode_success"], second["episode_success"]
    if len(a) != len(b) or len(a) != first["episodes"] or len(b) != second["episodes"]:
        raise ValueError(f"the records' episode lists differ in length ({len(a)} vs {len(b)})")
    outcomes = Counter(zip(map(bool, a), map(bool, b), strict=True))
    only_first, only_second = outcomes[True, False], outcomes[False, True]
    discordant = only_first + only_second
    tail = sum(math.comb(discordant, i) for i in range(min(only_first, only_second) + 1))
    p_value = min(1.0, 2 * tail / 2**discordant) if discordant else 1.0
    return {
        "episodes": len(a),
        "both": outcomes[True, True],
        "only_first": only_first,
        "only_second": only_second,
        "neither": outcomes[False, False],
        "mcnemar_exact_p": p_value,
    }


def machine_description() -> dict[str, Any]:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform()}


def write_json_record(path: Path | str, record: dict[str, Any]) -> Path:
    """Write a JSON record atomically (a temporary file, then a rename), creating its folder."""
    import json

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(record, indent=1))
    os.replace(tmp, path)
    return path
