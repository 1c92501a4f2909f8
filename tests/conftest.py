"""Shared pytest setup: headless rendering and no Hub access during tests."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_DISABLE_XET", "1")
os.environ.setdefault("WANDB_MODE", "disabled")
