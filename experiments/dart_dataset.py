"""The DART-style training set: noisy-execution demos filtered to the clean demos' workspace, merged with
the clean demos.

    python experiments/dart_dataset.py \
        --clean_root=outputs/datasets/one_leg_low300 --clean_repo_id=local/one_leg_low300 \
        --noisy_root=outputs/datasets/one_leg_low500_dart8 --noisy_repo_id=local/one_leg_low500_dart8 \
        --out_root=outputs/datasets/one_leg_low300_dart8 --out_repo_id=local/one_leg_low300_dart8

Why filter: in about a third of the noisy episodes a burst drags the tabletop out of the fixture and
the expert finishes the assembly wherever it now stands, up to 35 cm from where clean demos ever go.
Those frames are valid but rare (about 1 % of them reach past x = 0.28 m), and the diffusion policy's
MIN_MAX action normalization would stretch to cover them: the x range grows fivefold, so every
millimetre of precision near the socket costs five times as much of the network's output range. An
episode is kept when every commanded position stays within `tolerance` of the clean demos' range.

Both steps are LeRobot's own dataset tools (`lerobot-edit-dataset` delete_episodes and merge); the
kept/dropped episode lists go to `<out_root>/dart_filter.json`.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np

POSITION = slice(0, 3)  # the action's gripper-centre position (m)


def _positions(root: Path) -> tuple[np.ndarray, np.ndarray]:
    """Every frame's commanded position and its episode index, read from the dataset's parquet files."""
    import pandas as pd

    files = sorted((Path(root) / "data").glob("*/*.parquet"))
    if not files:
        raise FileNotFoundError(f"no data/*/*.parquet under {root}: not a LeRobot v3 dataset")
    frames = pd.concat([pd.read_parquet(f, columns=["action", "episode_index"]) for f in files])
    actions = np.stack(frames["action"].to_numpy())
    return actions[:, POSITION], frames["episode_index"].to_numpy()


def episodes_outside(noisy_root: Path, clean_root: Path, tolerance: float) -> tuple[list[int], list[int]]:
    """(kept, dropped) episode indices of the noisy dataset: dropped when any commanded position leaves
    the clean dataset's per-axis [min, max] by more than `tolerance` metres."""
    if tolerance < 0:
        raise ValueError(f"tolerance must be >= 0 m, got {tolerance}")
    clean, _ = _positions(clean_root)
    low, high = clean.min(axis=0) - tolerance, clean.max(axis=0) + tolerance
    positions, episodes = _positions(noisy_root)
    outside = ((positions < low) | (positions > high)).any(axis=1)
    dropped = sorted({int(e) for e in episodes[outside]})
    kept = sorted({int(e) for e in episodes} - set(dropped))
    return kept, dropped


def build(args: argparse.Namespace) -> dict:
    from lerobot.datasets.dataset_tools import delete_episodes, merge_datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out_root = Path(args.out_root)
    if out_root.exists():
        raise FileExistsError(f"{out_root} exists; remove it or pick another --out_root")
    kept, dropped = episodes_outside(Path(args.noisy_root), Path(args.clean_root), args.tolerance)
    if not kept:
        raise ValueError(
            f"no episode of {args.noisy_root} stays within {args.tolerance} m of the clean range"
        )
    noisy = LeRobotDataset(args.noisy_repo_id, root=args.noisy_root)
    clean = LeRobotDataset(args.clean_repo_id, root=args.clean_root)
    if not args.with_clean:
        if not dropped:
            raise ValueError(f"every episode of {args.noisy_root} is in range: use it as it is")
        merged = delete_episodes(noisy, dropped, output_dir=out_root, repo_id=args.out_repo_id)
    else:
        filtered_root = out_root.with_name(out_root.name + "_filtered_tmp")
        shutil.rmtree(filtered_root, ignore_errors=True)
        filtered = (
            delete_episodes(noisy, dropped, output_dir=filtered_root, repo_id=args.noisy_repo_id + "_inrange")
            if dropped
            else noisy
        )
        merged = merge_datasets([clean, filtered], output_repo_id=args.out_repo_id, output_dir=out_root)
        shutil.rmtree(filtered_root, ignore_errors=True)
    record = {
        "clean": {
            "root": str(args.clean_root),
            "episodes": clean.meta.total_episodes,
            "merged": args.with_clean,
        },
        "noisy": {"root": str(args.noisy_root), "episodes": noisy.meta.total_episodes},
        "out_root": str(out_root),
        "tolerance_m": args.tolerance,
        "noisy_kept": kept,
        "noisy_dropped": dropped,
        "episodes": merged.meta.total_episodes,
        "frames": merged.meta.total_frames,
    }
    (out_root / "dart_filter.json").write_text(json.dumps(record, indent=1))
    return record


def _bool(text: str) -> bool:
    if text.lower() not in ("true", "false"):
        raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")
    return text.lower() == "true"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--clean_root", required=True)
    parser.add_argument("--clean_repo_id", required=True)
    parser.add_argument("--noisy_root", required=True)
    parser.add_argument("--noisy_repo_id", required=True)
    parser.add_argument("--out_root", required=True)
    parser.add_argument("--out_repo_id", required=True)
    parser.add_argument(
        "--tolerance", type=float, default=0.02, help="metres beyond the clean range (default 0.02)"
    )
    parser.add_argument(
        "--with_clean",
        type=_bool,
        default=True,
        help="merge the kept noisy episodes with the clean demos (default true; false: the kept ones only)",
    )
    record = build(parser.parse_args(argv))
    print(
        f"kept {len(record['noisy_kept'])} of {record['noisy']['episodes']} noisy episodes "
        f"(dropped {len(record['noisy_dropped'])} that leave the clean range by more than "
        f"{record['tolerance_m'] * 1000:.0f} mm)"
        + (f"; merged with {record['clean']['episodes']} clean ones" if record["clean"]["merged"] else "")
        + ": "
        f"{record['episodes']} episodes, {record['frames']} frames in {record['out_root']}"
    )


if __name__ == "__main__":
    main()
