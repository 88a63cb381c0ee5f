"""MuJoCo test bed: one table-top scene family, one gripper, the Marble and Phone tasks and a pretraining suite.

`import tasks` registers every task in `ppsmm.registry.TASKS`; `tasks.make(name, **overrides)` builds one.
"""
from __future__ import annotations

from typing import Any

from ppsmm.registry import TASKS
from tasks.tabletop import TableTopTask, TaskConfig, config_with
from tasks import marble, phone, suite  # noqa: F401  (registrations)
from tasks.suite import PRETRAIN_TASKS


def make(name: str, **overrides: Any) -> TableTopTask:
    """Build the registered task `name` with config overrides; an unknown key raises naming it and the valid keys.

    >>> task = make("marble", image_size=32)
    >>> obs, info = task.reset(seed=0)
    """
    cls = TASKS.get(name)
    return cls(config_with(cls, overrides))


__all__ = ["PRETRAIN_TASKS", "TASKS", "TableTopTask", "TaskConfig", "make"]
