"""Demonstrations in the off-policy learner's replay: LeRobot datasets (as `lerobot-korr-collect` writes
them) turned into transitions the residual's critic can learn from, each demo frame relabelled with the
base's own action there (ResFiT's `use_base_policy_for_base_actions`).

A demo transition at frame t of an episode of T frames holds:

- x_t: the frame's state, normalized by the base's pre-processor and clipped, as the rollouts' x;
- a_base_t: the base's action at frame t: the first action of a fresh base chunk predicted from the
  episode's frames up to t. A base that takes an observation history (the diffusion base, `n_obs_steps`
  frames) sees frames t-n+1..t, with the episode's first frame repeated before its start, as LeRobot's
  `populate_queues` fills a fresh queue. Online, the base executes step t of a chunk started up to
  `n_action_steps - 1` frames earlier; a demo has no such chunk, so relabelling every frame with step 0 of a
  chunk started there is the one choice that is the base's real action at every frame (each frame is the
  start of a chunk the base could have begun there);
- a_exe_t: the demonstrated action in the normalized space the rollouts execute from, i.e. through the
  inverse of the base's post-processor (the map from a normalized action to the env's), so that the env
  would execute the demonstrated action from it, as from an online a_exe. (The pre-processor's action
  statistics are the same in a base trained on its data; one whose post-processor was changed alone,
  as the learning tests' broken base, would otherwise show the demos their own actions moved by it.)
- the reward (`next.reward`; without it `next.success`; without both 0), x_{t+1} and a_base_{t+1};
- the episode's last frame has no next frame: it is a terminal transition when the episode ended in
  success (`next.success`, or a reward > 0 without it) or when `truncation_as_done`, and otherwise left out,
  the frame before it then ending the episode as a cut (bootstrapped from the last frame's state).

The relabelling runs the base once per demo frame (tens of minutes for 300 episodes on 2 CPU cores). With a
`cache_dir` its result is kept there under a key of everything that determines it (the base's weights and
sampler, the frames it read, the seed, the batch size and the library versions), so a second run on the
same base and demos (another variant, a rerun) reads it instead.

Why not LeRobot's `ReplayBuffer.from_lerobot_dataset`: it reads the dataset one `dataset[i]` at a time,
stores the dataset's own action with no base action, and counts every episode end as done and truncated
at once. The columns are read here in one pass and the base runs batched over all frames.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from lerobot_korr.rl.replay import TransitionReplay

logger = logging.getLogger(__name__)

RELABEL_BATCH = 256


def open_dataset(name: str) -> Any:
    """A `LeRobotDataset` from a local dataset root (a folder) or a Hub repo id."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    path = Path(name).expanduser()
    if path.is_dir():
        return LeRobotDataset(f"local/{path.name}", root=path)
    return LeRobotDataset(name)


def check_demo_reward_shaping(root: Path, name: str, reward_shaping: float) -> None:
    """Demo dataset `name` (opened, at `root`) must hold the env's rewards: its `next.reward` is replayed
    beside the online ones. lerobot-korr-collect records the shaping weight it collected with; a dataset
    without that record (an older collection or another tool's) is taken as the sparse reward, which only a
    shaped env refuses."""
    from lerobot_korr.scripts.collect_demos import COLLECT_RECORD

    record = Path(root) / COLLECT_RECORD
    recorded = float(json.loads(record.read_text())["reward_shaping"]) if record.exists() else None
    if (recorded if recorded is not None else 0.0) == reward_shaping:
        return
    what = (
        f"was collected with reward_shaping={recorded}"
        if recorded is not None
        else (f"has no {COLLECT_RECORD} (its rewards are taken as the sparse success reward)")
    )
    raise ValueError(
        f"demo dataset {name} {what}, but the env's reward_shaping is {reward_shaping}: the replay would mix "
        "two rewards. Collect the demos with lerobot-korr-collect --reward_shaping="
        f"{reward_shaping} (the same seeds give the same frames, so the relabel cache still applies)"
    )


def executed_normalized_action(policy: Any, raw: Tensor) -> Tensor:
    """Raw env actions (N, A) -> the normalized actions the base's post-processor maps to them.

    The post-processor is an affine map per dimension (LeRobot's unnormalizer: mean/std, min/max or
    quantiles), read off at 0 and 1 and checked at a third point. A dimension it maps to a constant (a
    feature constant in the base's data) executes the same whatever its value: there the pre-processor's
    normalization is kept."""
    n = policy.action_dim
    probe = torch.stack([torch.zeros(n), torch.ones(n), torch.full((n,), -0.5)])
    mapped = policy.unnormalize_action(probe.to(policy.frozen_base.device)).float().cpu()
    offset, scale = mapped[0], mapped[1] - mapped[0]
    if not torch.allclose(mapped[2], offset - 0.5 * scale, atol=1e-5, rtol=1e-4):
        raise ValueError("the base's action post-processor is not an affine map per dimension")
    fallback = policy.normalize_action(raw).float().cpu()
    invertible = scale != 0
    return torch.where(invertible, (raw.float() - offset) / torch.where(invertible, scale, 1.0), fallback)


def check_dataset_features(policy: Any, dataset: Any, name: str) -> None:
    """Refuse a demo dataset whose observations or action do not fit the base, naming the feature."""
    from lerobot.utils.constants import ACTION
    from lerobot.utils.feature_utils import dataset_to_policy_features

    features = dataset_to_policy_features(dataset.meta.features)
    if ACTION not in features:
        raise ValueError(f"demo dataset {name} has no 'action' feature")
    inputs = {k: v for k, v in features.items() if k != ACTION}
    try:
        policy.frozen_base.check_features(inputs, {ACTION: features[ACTION]})
    except ValueError as e:
        raise ValueError(f"demo dataset {name} does not fit the base: {e}") from e


def read_columns(dataset: Any, keys: list[str], max_episodes: int | None) -> dict[str, Tensor]:
    """The columns `keys` (float32) plus `episode_index` and whichever of `next.reward`, `next.success`,
    `next.done` the dataset has, for its first `max_episodes` episodes (all when None)."""
    table = dataset.hf_dataset.with_format("numpy")
    names = set(table.column_names)
    missing = [k for k in keys if k not in names]
    if missing:
        raise ValueError(
            f"demo dataset {dataset.repo_id} lacks {missing}, which the base needs (it has {sorted(names)})"
        )
    episode = torch.from_numpy(np.asarray(table["episode_index"]).astype(np.int64).reshape(-1))
    keep = torch.ones_like(episode, dtype=torch.bool)
    if max_episodes is not None:
        first = torch.unique_consecutive(episode)[:max_episodes]
        keep = torch.isin(episode, first)
    columns = {"episode_index": episode[keep]}
    for key in keys:
        columns[key] = torch.from_numpy(np.stack(table[key]).astype(np.float32))[keep]
    for key in ("next.reward", "next.success", "next.done"):
        if key in names:
            columns[key] = torch.from_numpy(np.asarray(np.stack(table[key])).astype(np.float32).reshape(-1))[
                keep
            ]
    return columns


def history_index(episode: Tensor, n_obs_steps: int) -> Tensor:
    """(N, n_obs_steps) frame indices of each frame's observation history within its episode: frames
    t-n+1..t, the episode's first frame standing in for those before its start."""
    n = episode.shape[0]
    frame = torch.arange(n)
    starts = torch.ones(n, dtype=torch.bool)
    starts[1:] = episode[1:] != episode[:-1]
    start_of = torch.cummax(torch.where(starts, frame, torch.zeros_like(frame)), dim=0).values
    lags = torch.arange(n_obs_steps - 1, -1, -1)
    return torch.maximum(frame[:, None] - lags[None, :], start_of[:, None])


def relabel_key(policy: Any, inputs: dict[str, Tensor], seed: int) -> str:
    """A sha256 of everything the relabelled actions depend on: the base's weights, its own config and the
    sampler the `korr` config sets on it, the input rows, the seed, the batch size and library versions."""
    import diffusers
    import lerobot

    digest = hashlib.sha256()
    base = policy.frozen_base
    for name, tensor in sorted(base.policy.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    # The base's path is left out (its weights are hashed): the same base in another clone shares entries.
    sampler = {
        k: v for k, v in vars(policy.config).items() if k.startswith("base_") and k != "base_policy_path"
    }
    described = {
        "base_config": _jsonable(vars(base.config)),
        "sampler": _jsonable(sampler),
        "seed": seed,
        "batch": RELABEL_BATCH,
        "versions": [torch.__version__, lerobot.__version__, diffusers.__version__],
    }
    digest.update(json.dumps(described, sort_keys=True).encode())
    for key in sorted(inputs):
        digest.update(key.encode())
        digest.update(inputs[key].detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


def _jsonable(value: Any) -> Any:
    return json.loads(json.dumps(value, default=repr))


@torch.no_grad()
def relabel_base_actions(
    policy: Any,
    normalized: dict[str, Tensor],
    episode: Tensor,
    seed: int,
    cache_dir: str | Path | None = None,
) -> Tensor:
    """The base's action (N, A) at every frame: the first action of a fresh chunk from the frame's
    observation history (module docstring). `normalized`: the base's input columns (N, ...), normalized.

    The base's sampler draws noise from the global RNG; it runs under a forked RNG seeded with `seed`, so
    the relabelling is the same every time and leaves the run's random streams untouched. With `cache_dir`
    the result is read from there when an earlier run computed it (`relabel_key`), else computed and kept."""
    base = policy.frozen_base
    if base.takes_history:
        index = history_index(episode, base.n_obs_steps)
        inputs = {k: v[index] for k, v in normalized.items()}
    else:
        inputs = dict(normalized)
    cached = None
    if cache_dir is not None:
        cached = Path(cache_dir).expanduser() / f"{relabel_key(policy, inputs, seed)}.safetensors"
        if cached.exists():
            from safetensors.torch import load_file

            logger.info("Demo base actions read from %s", cached)
            return load_file(cached)["a_base"]
    n = episode.shape[0]
    device = base.device
    devices = [device] if device.type == "cuda" else []
    out = []
    # The base runs once per demo frame: minutes for a few hundred episodes on a CPU, so it shows a bar.
    progress = tqdm(total=n, desc="relabel demos", unit="frame", disable=n <= RELABEL_BATCH)
    with torch.random.fork_rng(devices=devices), progress:
        torch.manual_seed(seed)
        for start in range(0, n, RELABEL_BATCH):
            rows = {k: v[start : start + RELABEL_BATCH].to(device) for k, v in inputs.items()}
            out.append(policy.fresh_chunk_actions(rows).float().cpu())
            progress.update(min(RELABEL_BATCH, n - start))
    actions = torch.cat(out) if out else torch.zeros(0, policy.action_dim)
    if cached is not None:
        from safetensors.torch import save_file

        cached.parent.mkdir(parents=True, exist_ok=True)
        partial = cached.with_name(f"{cached.name}.{os.getpid()}.tmp")
        save_file({"a_base": actions.contiguous()}, str(partial))
        partial.replace(cached)  # atomic: a reader never sees half a file
    return actions


def demo_columns(
    policy: Any, name: str, max_episodes: int | None = None, reward_shaping: float | None = None
) -> dict[str, Tensor]:
    """The columns of demo dataset `name` a policy's replay reads (its base's inputs and the action, see
    `read_columns`), the dataset checked against the policy's features first, and, given the env's
    `reward_shaping`, its rewards against the env's (`check_demo_reward_shaping`)."""
    dataset = open_dataset(name)
    check_dataset_features(policy, dataset, name)
    if reward_shaping is not None:
        check_demo_reward_shaping(dataset.root, name, reward_shaping)
    return read_columns(dataset, [*policy.frozen_base.input_keys, "action"], max_episodes)


def demo_actions(
    policy: Any, columns: dict[str, Tensor], seed: int, cache_dir: str | Path | None = None
) -> tuple[dict[str, Tensor], Tensor, Tensor]:
    """On every demo frame: the base's normalized inputs, the base's own action there (relabelled, see
    `relabel_base_actions`) and the demo's action, both actions in the executed normalized units."""
    base = policy.frozen_base
    normalized = base.preprocess({k: columns[k] for k in base.input_keys})
    normalized = {k: normalized[k].float() for k in base.input_keys}
    a_base = relabel_base_actions(policy, normalized, columns["episode_index"], seed, cache_dir)
    return normalized, a_base, executed_normalized_action(policy, columns["action"])


def demo_transitions(
    policy: Any,
    columns: dict[str, Tensor],
    truncation_as_done: bool,
    seed: int,
    cache_dir: str | Path | None = None,
) -> dict[str, Tensor]:
    """The demo transitions (M, 1, ...) of one dataset's columns, as `TransitionReplay.add_rows` takes
    them (see the module docstring for what each holds)."""
    episode = columns["episode_index"]
    n = episode.shape[0]
    normalized, a_base, a_exe = demo_actions(policy, columns, seed, cache_dir)
    x = policy.normalized_state(normalized).cpu()
    if "next.reward" in columns:
        reward = columns["next.reward"]
    elif "next.success" in columns:
        reward = columns["next.success"]
    else:
        reward = torch.zeros(n)
    success = columns["next.success"] > 0 if "next.success" in columns else reward > 0

    last = torch.ones(n, dtype=torch.bool)  # the last frame of its episode
    last[:-1] = episode[1:] != episode[:-1]
    # The last frame is a transition only when it ended the episode with no next state to bootstrap from.
    terminal_last = last & (success | torch.tensor(truncation_as_done))
    keep = ~last | terminal_last
    nxt = torch.clamp(torch.arange(n) + 1, max=n - 1)
    nxt = torch.where(last, torch.arange(n), nxt)
    ended = last.clone()
    # Frames whose next frame is a dropped last frame end their episode there, as a cut.
    cut = torch.zeros(n, dtype=torch.bool)
    cut[:-1] = last[1:] & ~terminal_last[1:] & ~last[:-1]
    ended |= cut
    rows = {
        "x": x,
        "a_base": a_base,
        "a_exe": a_exe,
        "reward": reward.float(),
        "x_next": x[nxt],
        "a_base_next": a_base[nxt],
        "terminal": terminal_last,
        "ended": ended,
        "dynamics_mask": (~last).float(),
    }
    return {k: v[keep].unsqueeze(1) for k, v in rows.items()}


def load_demo_replay(
    policy: Any,
    datasets: list[str],
    max_episodes: int | None,
    n_step: int,
    gamma: float,
    truncation_as_done: bool,
    seed: int,
    generator: torch.Generator | None = None,
    cache_dir: str | Path | None = None,
    reward_shaping: float = 0.0,
) -> TransitionReplay | None:
    """A replay of every listed dataset's demo transitions (one column; episodes one after another, each
    ended at its last transition), or None when `datasets` is empty. `cache_dir`: where relabelled base
    actions are kept across runs (`relabel_base_actions`); `reward_shaping`: the env's, which each
    dataset's rewards must have been recorded with (`check_demo_reward_shaping`)."""
    if not datasets:
        return None
    base = policy.frozen_base
    not_state = [k for k in base.input_keys if k not in base.state_keys]
    if not_state:
        raise ValueError(
            f"demo relabelling reads state-only bases; this base also needs {not_state} (images are not "
            "read from the demo datasets)"
        )
    # Every dataset is opened and checked before the first is relabelled (minutes a dataset).
    all_columns = [demo_columns(policy, name, max_episodes, reward_shaping) for name in datasets]
    parts = []
    for i, (name, columns) in enumerate(zip(datasets, all_columns, strict=True)):
        if columns["episode_index"].numel() == 0:
            raise ValueError(f"demo dataset {name} has no frames")
        part = demo_transitions(policy, columns, truncation_as_done, seed + i, cache_dir)
        episodes = int(torch.unique_consecutive(columns["episode_index"]).numel())
        logger.info("Demo dataset %s: %d episodes, %d transitions", name, episodes, part["x"].shape[0])
        parts.append(part)
    rows = {k: torch.cat([p[k] for p in parts]) for k in parts[0]}
    count = int(rows["x"].shape[0])
    if count == 0:
        raise ValueError(f"the demo datasets {datasets} give no transitions")
    replay = TransitionReplay(
        count,
        1,
        policy.state_dim,
        policy.action_dim,
        n_step,
        gamma,
        generator=generator,
        device=base.device,
        demo=True,
    )
    replay.add_rows(**rows)
    return replay
