"""Shared pytest setup: headless rendering, no Hub access during tests, and no process left running."""

import os

import pytest
from processes import reaping

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_DISABLE_XET", "1")
os.environ.setdefault("WANDB_MODE", "disabled")


@pytest.fixture
def spawn():
    """`subprocess.Popen` for a test that starts a long process and stops it itself; what the test leaves
    running is killed at teardown (`processes.reaping`)."""
    with reaping() as start:
        yield start
