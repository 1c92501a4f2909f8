"""Atomic checkpoint writing, the `last` link, pruning and RNG/training-state round trips."""

import errno
import os
import random
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from lerobot_korr.rl.checkpoint import (
    CheckpointError,
    atomic_write_dir,
    check_writable,
    last_checkpoint,
    load_training_state,
    lock_run_dir,
    prune_checkpoints,
    rng_state,
    save_training_state,
    set_rng_state,
    update_last_link,
)


def _write(content: str):
    def write(tmp: Path) -> None:
        (tmp / "sub").mkdir()
        (tmp / "sub" / "file.txt").write_text(content)

    return write


def test_atomic_write_creates_and_replaces(tmp_path):
    target = tmp_path / "ckpt" / "000001"
    atomic_write_dir(target, _write("one"))
    assert (target / "sub" / "file.txt").read_text() == "one"
    atomic_write_dir(target, _write("two"))
    assert (target / "sub" / "file.txt").read_text() == "two"
    assert sorted(p.name for p in target.parent.iterdir()) == ["000001"]  # no temp dirs left


def test_failed_write_leaves_previous_checkpoint_intact(tmp_path):
    target = tmp_path / "000001"
    atomic_write_dir(target, _write("good"))

    def failing(tmp: Path) -> None:
        (tmp / "partial.bin").write_bytes(b"x" * 10)
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(CheckpointError, match="No space left on device") as info:
        atomic_write_dir(target, failing)
    assert str(target) in str(info.value)
    assert (target / "sub" / "file.txt").read_text() == "good"
    assert not (target / "partial.bin").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["000001"]


def test_unwritable_location_is_a_clear_error(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    with pytest.raises(CheckpointError, match="not writable"):
        check_writable(blocker / "run")
    with pytest.raises(CheckpointError, match="cannot create a checkpoint"):
        atomic_write_dir(blocker / "checkpoints" / "000001", _write("x"))


def test_last_link_and_pruning(tmp_path):
    for i in range(1, 5):
        atomic_write_dir(tmp_path / f"{i:06d}", _write(str(i)))
        update_last_link(tmp_path, f"{i:06d}")
    assert os.readlink(tmp_path / "last") == "000004"  # relative: the run dir can be moved
    assert last_checkpoint(tmp_path.parent / tmp_path.name / "..") is None
    prune_checkpoints(tmp_path, keep=2)
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.isdigit()) == ["000003", "000004"]
    run = tmp_path.parent
    (run / "checkpoints").symlink_to(tmp_path.name)
    assert last_checkpoint(run) == (tmp_path / "000004").resolve()


def test_rng_state_round_trip_through_weights_only_load(tmp_path):
    gen = torch.Generator().manual_seed(3)
    random.seed(1)
    np.random.seed(2)
    torch.manual_seed(3)
    np.random.randn()  # leave a cached gaussian in numpy's state
    state = rng_state(gen)
    save_training_state(tmp_path, {"rng": state, "step": torch.tensor(5)}, {"iteration": 5})
    expected = (random.random(), np.random.randn(), torch.rand(2), torch.rand(2, generator=gen))

    random.seed(99)
    np.random.seed(99)
    torch.manual_seed(99)
    loaded, meta = load_training_state(tmp_path)  # torch.load(weights_only=True) inside
    set_rng_state(loaded["rng"], gen)
    assert meta == {"iteration": 5}
    got = (random.random(), np.random.randn(), torch.rand(2), torch.rand(2, generator=gen))
    assert got[0] == expected[0] and got[1] == expected[1]
    assert torch.equal(got[2], expected[2]) and torch.equal(got[3], expected[3])


def test_corrupt_training_state_is_a_clear_error(tmp_path):
    save_training_state(tmp_path, {"a": torch.zeros(1)}, {"iteration": 1})
    (tmp_path / "training_state.pt").write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="cannot read the training state"):
        load_training_state(tmp_path)


def test_run_dir_lock_refuses_a_second_holder_until_the_first_process_ends(tmp_path):
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time; from lerobot_korr.rl.checkpoint import lock_run_dir; "
            f"lock = lock_run_dir({str(tmp_path)!r}); print('locked', flush=True); time.sleep(120)",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(CheckpointError, match=f"in use by another trainer \\(pid {holder.pid} holds"):
            lock_run_dir(tmp_path)
    finally:
        holder.kill()
        holder.wait()
    # The kernel released the dead process's lock: no stale lock to clean up by hand.
    lock = lock_run_dir(tmp_path)
    assert (tmp_path / ".trainer.lock").read_text() == f"{os.getpid()}\n"
    lock.close()
    lock_run_dir(tmp_path).close()
