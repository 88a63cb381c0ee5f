"""MuJoCo test bed: one table-top scene family, one gripper, the Marble and Phone tasks and a pretraining suite.

`import tasks` registers every task in `ppsmm.registry.TASKS`; `tasks.make(name, **overrides)` builds one.
"""
from __future__ import annotations

import os
from typing import Any

# Headless rendering unless the user chose a backend: MuJoCo reads MUJOCO_GL when it is first imported, and every
# entry point (the CLI, `python -m` diagnostics, spawned env workers) imports this package before it.
os.environ.setdefault("MUJOCO_GL", "egl")

from ppsmm.registry import TASKS  # noqa: E402
from tasks.tabletop import TableTopTask, TaskConfig, config_with  # noqa: E402
from tasks import marble, phone, suite  # noqa: F401,E402  (registrations)
from tasks.suite import PRETRAIN_TASKS  # noqa: E402


def make(name: str, **overrides: Any) -> TableTopTask:
    """Build the registered task `name` with config overrides; an unknown key raises naming it and the valid keys.

    >>> task = make("marble", image_size=32)
    >>> obs, info = task.reset(seed=0)
    """
    cls = TASKS.get(name)
    return cls(config_with(cls, overrides))


__all__ = ["PRETRAIN_TASKS", "TASKS", "TableTopTask", "TaskConfig", "make"]
