"""A LeRobot dataset held in memory as normalized tensors, sampled in the windows LeRobot's loader gives.

`lerobot-train` gathers every sample's observation and action windows from parquet through a
DataLoader: about 4 ms of CPU a sample here, 70 % of a step on two cores. A low-dimensional
dataset (28k frames of 68 floats is 8 MB) fits in memory many times over, so this module reads it
once, normalizes it once with the policy's own saved preprocessor, and builds each batch by
indexing. The windows follow LeRobot's rules exactly (`DatasetReader._get_query_indices`): indices
outside an episode clamp to its first or last frame and are flagged in `<key>_is_pad`, and the last
`drop_n_last_frames` frames of each episode never start a sample (`EpisodeAwareSampler`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch import Tensor


class InMemoryFrames:
    """Every frame of a dataset's low-dimensional features, normalized, with episode bounds."""

    def __init__(
        self,
        columns: dict[str, Tensor],
        episode_from: Sequence[int],
        episode_to: Sequence[int],
        delta_indices: dict[str, list[int]],
        drop_n_last_frames: int = 0,
    ) -> None:
        lengths = {key: len(value) for key, value in columns.items()}
        if len(set(lengths.values())) != 1:
            raise ValueError(f"columns differ in length: {lengths}")
        missing = sorted(set(delta_indices) - set(columns))
        if missing:
            raise ValueError(f"the policy needs features the dataset lacks: {missing}")
        self.columns = columns
        self.delta_indices = {key: torch.as_tensor(d, dtype=torch.long) for key, d in delta_indices.items()}
        self.num_frames = next(iter(lengths.values()))
        starts = torch.as_tensor(list(episode_from), dtype=torch.long)
        ends = torch.as_tensor(list(episode_to), dtype=torch.long)
        if len(starts) == 0 or ends[-1] > self.num_frames or bool((ends <= starts).any()):
            raise ValueError("episode bounds do not fit the frames")
        # Per frame: the bounds of the episode it belongs to (frames outside every episode get none).
        self.frame_start = torch.full((self.num_frames,), -1, dtype=torch.long)
        self.frame_end = torch.full((self.num_frames,), -1, dtype=torch.long)
        sample_starts = []
        for start, end in zip(starts.tolist(), ends.tolist(), strict=True):
            self.frame_start[start:end] = start
            self.frame_end[start:end] = end
            sample_starts.append(torch.arange(start, max(start, end - drop_n_last_frames)))
        self.sample_indices = torch.cat(sample_starts)
        if len(self.sample_indices) == 0:
            raise ValueError(
                f"no frame can start a sample: every episode is within {drop_n_last_frames} frames"
            )

    @classmethod
    def from_dataset(
        cls,
        dataset,
        delta_indices: dict[str, list[int]],
        normalize: Callable[[dict[str, Tensor]], dict[str, Tensor]],
        drop_n_last_frames: int = 0,
    ) -> InMemoryFrames:
        """Read `dataset` (a `LeRobotDataset`) once; `normalize` maps raw columns to normalized ones."""
        keys = list(delta_indices)
        table = dataset.hf_dataset.with_format("numpy")
        raw = {key: torch.from_numpy(np.stack(table[key]).astype(np.float32)) for key in keys}
        episodes = dataset.meta.episodes
        return cls(
            normalize(raw),
            episodes["dataset_from_index"],
            episodes["dataset_to_index"],
            delta_indices,
            drop_n_last_frames,
        )

    @classmethod
    def for_policy(cls, dataset, config, preprocessor: Callable[[dict], dict]) -> InMemoryFrames:
        """The windows `config`'s policy trains on, from `dataset`, normalized by `preprocessor`."""
        delta = {key: config.observation_delta_indices for key in config.input_features}
        delta["action"] = config.action_delta_indices

        def normalize(columns: dict[str, Tensor]) -> dict[str, Tensor]:
            # The saved preprocessor's own normalizer, so training sees exactly what inference will.
            out = preprocessor(dict(columns))
            return {key: out[key].float().cpu() for key in columns}

        return cls.from_dataset(dataset, delta, normalize, config.drop_n_last_frames)

    def __len__(self) -> int:
        return len(self.sample_indices)

    def batch(self, frames: Tensor) -> dict[str, Tensor]:
        """The training batch for these starting frames: each key's window and its `_is_pad` mask."""
        frames = frames.long()
        start = self.frame_start[frames, None]
        end = self.frame_end[frames, None]
        out = {}
        for key, deltas in self.delta_indices.items():
            query = frames[:, None] + deltas[None, :]
            out[key] = self.columns[key][torch.maximum(start, torch.minimum(end - 1, query))]
            out[f"{key}_is_pad"] = (query < start) | (query >= end)
        return out


class EpochSampler:
    """Starting frames in a fresh random order each epoch, resumable from (epoch, position)."""

    def __init__(self, indices: Tensor, batch_size: int, seed: int) -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size must be positive, got {batch_size}")
        self.indices, self.batch_size, self.seed = indices, batch_size, seed
        self.epoch, self.position = 0, 0
        self._order = self._permutation(0)

    def _permutation(self, epoch: int) -> Tensor:
        generator = torch.Generator().manual_seed(self.seed * 1_000_003 + epoch)
        return self.indices[torch.randperm(len(self.indices), generator=generator)]

    def next_batch(self) -> Tensor:
        """The next `batch_size` starting frames; an epoch's last partial batch is topped up from the next."""
        parts, needed = [], self.batch_size
        while needed:
            take = self._order[self.position : self.position + needed]
            parts.append(take)
            needed -= len(take)
            self.position += len(take)
            if self.position >= len(self._order):
                self.epoch, self.position = self.epoch + 1, 0
                self._order = self._permutation(self.epoch)
        return torch.cat(parts)

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch, "position": self.position, "seed": self.seed}

    def load_state_dict(self, state: dict[str, int]) -> None:
        if state["seed"] != self.seed:
            raise ValueError(f"sampler state is for seed {state['seed']}, this run uses seed {self.seed}")
        self.epoch, self.position = int(state["epoch"]), int(state["position"])
        self._order = self._permutation(self.epoch)
