"""experiments/dart_dataset.py: noisy episodes that leave the clean demos' position range by more than the
tolerance are dropped, the rest are merged with the clean demos into one LeRobot dataset, and an existing
output is refused."""

import json
from pathlib import Path

import numpy as np
import pytest
from experiment_modules import load_experiment
from policy_fixtures import ACTION_DIM, ENV_STATE_DIM, FPS, STATE_DIM


def _dataset(root: Path, repo_id: str, x_offsets: list[float], length: int = 6) -> None:
    """One episode per offset; the commanded x sweeps [0.40, 0.50] m plus that offset."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        "observation.state": {"dtype": "float32", "shape": (STATE_DIM,), "names": None},
        "observation.environment_state": {"dtype": "float32", "shape": (ENV_STATE_DIM,), "names": None},
        "action": {"dtype": "float32", "shape": (ACTION_DIM,), "names": None},
    }
    dataset = LeRobotDataset.create(repo_id=repo_id, fps=FPS, features=features, root=root, use_videos=False)
    for offset in x_offsets:
        for x in np.linspace(0.40, 0.50, length):
            action = np.zeros(ACTION_DIM, dtype=np.float32)
            action[:3] = (x + offset, 0.0, 0.1)
            dataset.add_frame(
                {
                    "observation.state": np.zeros(STATE_DIM, dtype=np.float32),
                    "observation.environment_state": np.zeros(ENV_STATE_DIM, dtype=np.float32),
                    "action": action,
                    "task": "one_leg",
                }
            )
        dataset.save_episode()
    dataset.finalize()


def test_noisy_episodes_outside_the_clean_range_are_dropped_and_the_rest_merged(tmp_path):
    dart = load_experiment("dart_dataset")
    _dataset(tmp_path / "clean", "local/clean", [0.0, 0.0])
    # inside; 1 cm past the clean maximum (kept at 2 cm tolerance); 5 cm past it; 3 cm below the minimum
    _dataset(tmp_path / "noisy", "local/noisy", [0.0, 0.01, 0.05, -0.03])

    kept, dropped = dart.episodes_outside(tmp_path / "noisy", tmp_path / "clean", tolerance=0.02)
    assert (kept, dropped) == ([0, 1], [2, 3])
    assert dart.episodes_outside(tmp_path / "noisy", tmp_path / "clean", tolerance=0.0) == ([0], [1, 2, 3])

    flags = [
        f"--clean_root={tmp_path / 'clean'}",
        "--clean_repo_id=local/clean",
        f"--noisy_root={tmp_path / 'noisy'}",
        "--noisy_repo_id=local/noisy",
        f"--out_root={tmp_path / 'merged'}",
        "--out_repo_id=local/merged",
    ]
    dart.main(flags)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    merged = LeRobotDataset("local/merged", root=tmp_path / "merged")
    assert merged.meta.total_episodes == 4 and merged.meta.total_frames == 24
    xs = np.stack(merged.hf_dataset["action"])[:, 0]
    assert xs.max() == pytest.approx(0.51) and xs.min() == pytest.approx(0.40)
    record = json.loads((tmp_path / "merged" / "dart_filter.json").read_text())
    assert record["noisy_kept"] == [0, 1] and record["noisy_dropped"] == [2, 3]
    assert not (tmp_path / "merged_filtered_tmp").exists()

    with pytest.raises(FileExistsError, match="merged exists"):
        dart.main(flags)
    # a tolerance nothing exceeds keeps every noisy episode (LeRobot refuses an empty deletion)
    dart.main([*flags[:4], f"--out_root={tmp_path / 'all'}", "--out_repo_id=local/all", "--tolerance=1.0"])
    assert LeRobotDataset("local/all", root=tmp_path / "all").meta.total_episodes == 6
    # without the clean demos: the kept noisy episodes only
    dart.main(
        [*flags[:4], f"--out_root={tmp_path / 'kept'}", "--out_repo_id=local/kept", "--with_clean=false"]
    )
    kept_only = LeRobotDataset("local/kept", root=tmp_path / "kept")
    assert kept_only.meta.total_episodes == 2 and np.stack(kept_only.hf_dataset["action"])[:, 0].max() == (
        pytest.approx(0.51)
    )
    with pytest.raises(ValueError, match="tolerance must be >= 0"):
        dart.episodes_outside(tmp_path / "noisy", tmp_path / "clean", tolerance=-0.01)
