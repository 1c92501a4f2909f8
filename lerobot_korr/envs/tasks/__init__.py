"""Tasks by name. Each furniture task is one `Task` subclass."""

from __future__ import annotations

from lerobot_korr.envs.tasks.base import Task
from lerobot_korr.envs.tasks.lamp import LampTask
from lerobot_korr.envs.tasks.one_leg import OneLegTask, ReachTask
from lerobot_korr.envs.tasks.round_table import RoundTableTask

TASKS: dict[str, type[Task]] = {cls.name: cls for cls in (OneLegTask, RoundTableTask, LampTask, ReachTask)}


def make_task(name: str) -> Task:
    if name not in TASKS:
        raise ValueError(f"Unknown furniture task {name!r}; valid tasks: {', '.join(TASKS)}")
    return TASKS[name]()


__all__ = ["TASKS", "Task", "make_task", "OneLegTask", "RoundTableTask", "LampTask", "ReachTask"]
