"""Child processes a test starts and stops itself, reaped whatever the test does."""

from __future__ import annotations

import os
import signal
import subprocess
from collections.abc import Callable, Iterator
from contextlib import contextmanager


@contextmanager
def reaping() -> Iterator[Callable[..., subprocess.Popen]]:
    """A `subprocess.Popen` whose processes still running at the block's end (an assertion failed before
    the test stopped them) are killed, with their process group when they started one: a failure then
    costs one test, not the CPU of every test after it."""
    started: list[tuple[subprocess.Popen, bool]] = []

    def start(*args, **kwargs) -> subprocess.Popen:
        proc = subprocess.Popen(*args, **kwargs)
        started.append((proc, bool(kwargs.get("start_new_session"))))
        return proc

    try:
        yield start
    finally:
        for proc, own_group in started:
            if proc.poll() is None:
                if own_group:
                    os.killpg(proc.pid, signal.SIGKILL)
                else:
                    proc.kill()
                proc.wait()
