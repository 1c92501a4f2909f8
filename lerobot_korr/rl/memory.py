"""Resident memory of the trainer and of the processes it started (env workers), for the per-iteration
metrics: a leak in the trainer or in the simulation shows there first, as a column that keeps growing."""

from __future__ import annotations

import psutil

MB = 1024 * 1024


def resident_memory_mb(process: psutil.Process | None = None) -> dict[str, float]:
    """RSS in MiB of `process` (default: this one) and the sum over all of its descendants.

    The env workers are descendants (through the forkserver when that start method is used). A child that
    exits while it is being measured is skipped, not an error."""
    process = process or psutil.Process()
    children = 0
    for child in process.children(recursive=True):
        try:
            children += child.memory_info().rss
        except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
            continue
    return {
        "memory/trainer_rss_mb": process.memory_info().rss / MB,
        "memory/workers_rss_mb": children / MB,
    }
