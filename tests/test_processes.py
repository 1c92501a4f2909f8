"""The tests' own process reaping: a failed test leaves no trainer running behind it."""

from __future__ import annotations

import subprocess
import sys

import psutil
import pytest
from processes import reaping

SLEEPER = [sys.executable, "-c", "import time; time.sleep(120)"]
# A parent that starts a child of its own and sleeps: the pair a trainer and its env workers make.
PARENT = [
    sys.executable,
    "-c",
    "import subprocess, sys, time; subprocess.Popen([sys.executable, '-c', 'import time; time.sleep(120)']); "
    "print('started', flush=True); time.sleep(120)",
]


def test_a_process_left_running_by_a_failing_block_is_killed() -> None:
    with pytest.raises(AssertionError), reaping() as start:
        proc = start(SLEEPER)
        assert proc.poll() is None
        raise AssertionError("the test failed before stopping its process")
    assert proc.poll() is not None


def test_a_process_group_is_killed_with_its_children_and_a_stopped_process_is_left_alone() -> None:
    with reaping() as start:
        group = start(PARENT, start_new_session=True, stdout=subprocess.PIPE, text=True)
        assert group.stdout.readline().strip() == "started"
        children = psutil.Process(group.pid).children()
        done = start([sys.executable, "-c", "pass"])
        assert done.wait(timeout=60) == 0
    assert group.poll() is not None and children
    _, alive = psutil.wait_procs(children, timeout=10)
    assert not alive
    assert done.returncode == 0
