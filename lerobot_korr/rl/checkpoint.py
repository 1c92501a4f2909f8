"""Atomic training checkpoints.

Layout of a run directory::

    <output_dir>/checkpoints/<iteration:06d>/pretrained_model/   policy.save_pretrained + train_config.json
    <output_dir>/checkpoints/<iteration:06d>/training_state/     training_state.pt, training_state.json
    <output_dir>/checkpoints/last -> <iteration:06d>             (a relative symlink, like lerobot-train)
    <output_dir>/best/pretrained_model/, best/eval_info.json      the best policy by eval success
    <output_dir>/.trainer.lock                                    held (flock) by the trainer writing here

A checkpoint is written into a temporary sibling directory, flushed to disk, and renamed into place with
`os.replace`; the `last` link is swapped the same way. A failure (disk full, permissions) removes the
temporary directory and leaves the previous checkpoint and `last` untouched.

`training_state.pt` holds only tensors and plain Python values (optimizer states, RNG states, normalizer
statistics) so it loads with `torch.load(weights_only=True)`; the policy weights are safetensors. A run over
several processes stores rank 0's RNG state under `rng` and the others' under `rank_rng`, and the reward
normalizer's per-env returns of all ranks in env order, so its layout is that of one process.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import pickle
import random
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch

CHECKPOINTS_DIR = "checkpoints"
LAST_LINK = "last"
BEST_DIR = "best"
PRETRAINED_DIR = "pretrained_model"
TRAINING_STATE_DIR = "training_state"
RUN_LOCK_NAME = ".trainer.lock"
TRAINING_STATE_FILE = "training_state.pt"
TRAINING_META_FILE = "training_state.json"


class CheckpointError(RuntimeError):
    """A checkpoint could not be written or read; the message names the path and the cause."""


def _fsync_tree(root: Path) -> None:
    for dirpath, _dirnames, filenames in os.walk(root):
        for name in filenames:
            fd = os.open(os.path.join(dirpath, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
    _fsync_dir(root)


def _fsync_dir(path: Path) -> None:
    # Directory fsync makes the rename durable; not every filesystem supports it.
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def atomic_write_dir(target: Path, write: Callable[[Path], None]) -> Path:
    """Create directory `target` with the contents `write(tmp_dir)` produces, atomically.

    An existing `target` is replaced only after the new contents are complete.
    """
    target = Path(target)
    parent = target.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{target.name}-", dir=parent))
    except OSError as e:
        raise CheckpointError(f"cannot create a checkpoint under {parent}: {e}") from e
    try:
        write(tmp)
        _fsync_tree(tmp)
        if target.exists():
            # os.replace cannot overwrite a non-empty directory: move the old one aside first, so that at
            # every moment one complete copy exists under a known name.
            trash = Path(tempfile.mkdtemp(prefix=f".old-{target.name}-", dir=parent))
            os.replace(target, trash / target.name)
            os.replace(tmp, target)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(tmp, target)
        _fsync_dir(parent)
    except BaseException as e:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(e, OSError):
            raise CheckpointError(f"could not write checkpoint {target}: {e}") from e
        raise
    return target


def atomic_write_text(path: Path, text: str) -> None:
    """Write a small text file atomically (temp file in the same directory + os.replace)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".tmp-{path.name}-", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def update_last_link(checkpoints_dir: Path, name: str) -> None:
    """Point `checkpoints/last` at `name`, atomically (a new symlink renamed over the old one)."""
    link = checkpoints_dir / LAST_LINK
    tmp = checkpoints_dir / f".tmp-{LAST_LINK}-{os.getpid()}"
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    os.symlink(name, tmp)
    os.replace(tmp, link)
    _fsync_dir(checkpoints_dir)


def last_checkpoint(output_dir: Path) -> Path | None:
    """The directory `checkpoints/last` points at, or None for a run without checkpoints."""
    link = Path(output_dir) / CHECKPOINTS_DIR / LAST_LINK
    if not link.exists():
        return None
    return link.resolve()


def prune_checkpoints(checkpoints_dir: Path, keep: int) -> None:
    """Delete all but the `keep` newest numbered checkpoints (never the one `last` points at)."""
    if keep <= 0:
        return
    numbered = sorted(p for p in checkpoints_dir.iterdir() if p.is_dir() and p.name.isdigit())
    last = (checkpoints_dir / LAST_LINK).resolve() if (checkpoints_dir / LAST_LINK).exists() else None
    for old in numbered[:-keep]:
        if last is not None and old.resolve() == last:
            continue
        shutil.rmtree(old, ignore_errors=True)


def check_writable(output_dir: Path) -> None:
    """Fail early, with the path in the message, when the run directory cannot be written."""
    output_dir = Path(output_dir)
    try:
        output_dir.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-probe-", dir=output_dir)
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise CheckpointError(f"output_dir {output_dir} is not writable: {e}") from e


def lock_run_dir(output_dir: Path) -> IO[str]:
    """An exclusive lock on the run directory, held while the returned file stays open.

    Two trainers in one directory (a `--resume` started while the run still runs) would interleave their
    checkpoints, `last` links and metrics rows; the second is refused before it reads or writes anything.
    The kernel drops an flock when its process dies, so a killed run leaves no stale lock behind.
    """
    path = Path(output_dir) / RUN_LOCK_NAME
    handle = open(path, "a+")  # kept open by the caller: closing it releases the lock
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.seek(0)
        holder = handle.read().strip() or "unknown"
        handle.close()
        raise CheckpointError(
            f"{output_dir} is in use by another trainer (pid {holder} holds {path}). Wait for it to end "
            "or stop it (Ctrl-C or SIGTERM saves a checkpoint) before resuming, or use another --output_dir."
        ) from None
    handle.seek(0)
    handle.truncate()
    handle.write(f"{os.getpid()}\n")
    handle.flush()
    return handle


def rng_state(generator: torch.Generator | None = None) -> dict[str, Any]:
    """Python, numpy, torch (and an optional dedicated generator) RNG states as tensors and plain values."""
    py_version, py_internal, py_gauss = random.getstate()
    np_kind, np_keys, np_pos, np_has_gauss, np_cached = np.random.get_state()
    state: dict[str, Any] = {
        "python_version": py_version,
        "python_internal": torch.tensor(py_internal, dtype=torch.int64),
        "python_gauss": py_gauss,
        "numpy_kind": np_kind,
        "numpy_keys": torch.from_numpy(np.asarray(np_keys, dtype=np.int64)),
        "numpy_pos": int(np_pos),
        "numpy_has_gauss": int(np_has_gauss),
        "numpy_cached_gaussian": float(np_cached),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        # The diffusion noise and residual samples of a policy on the GPU come from the device's generator.
        state["cuda"] = torch.cuda.get_rng_state()
    if generator is not None:
        state["generator"] = generator.get_state()
    return state


def set_rng_state(state: dict[str, Any], generator: torch.Generator | None = None) -> None:
    random.setstate(
        (
            state["python_version"],
            tuple(int(v) for v in state["python_internal"].tolist()),
            state["python_gauss"],
        )
    )
    np.random.set_state(
        (
            state["numpy_kind"],
            state["numpy_keys"].numpy().astype(np.uint32),
            state["numpy_pos"],
            state["numpy_has_gauss"],
            state["numpy_cached_gaussian"],
        )
    )
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state(state["cuda"])
    if generator is not None and "generator" in state:
        generator.set_state(state["generator"])


def save_training_state(directory: Path, state: dict[str, Any], meta: dict[str, Any]) -> None:
    """`state`: tensors/plain values (torch.save); `meta`: JSON-able summary (iteration, env steps...)."""
    directory.mkdir(parents=True, exist_ok=True)
    torch.save(state, directory / TRAINING_STATE_FILE)
    (directory / TRAINING_META_FILE).write_text(json.dumps(meta, indent=2))


def load_training_state(directory: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    try:
        state = torch.load(directory / TRAINING_STATE_FILE, weights_only=True, map_location="cpu")
        meta = json.loads((directory / TRAINING_META_FILE).read_text())
    except (OSError, ValueError, RuntimeError, pickle.UnpicklingError, EOFError) as e:
        raise CheckpointError(f"cannot read the training state in {directory}: {e}") from e
    return state, meta
