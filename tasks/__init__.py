"""MuJoCo test bed: one table-top scene family, one gripper, the Marble and Phone tasks and a pretraining suite.

`import tasks` registers every task in `ppsmm.registry.TASKS` and, for each, a gymnasium id (`ppsmm/Phone-v0`,
`tasks.gym_envs`); `tasks.make(name, **overrides)` builds one (it is `ppsmm.envs.make_task`, which the core calls: the
registry imports this package on its first lookup).
"""
from __future__ import annotations

import os

# Headless rendering unless the user chose a backend: MuJoCo reads MUJOCO_GL when it is first imported, and only
# this package imports it, so every entry point (the CLI, `python -m` diagnostics, spawned env workers) gets here
# first, through the task registry.
os.environ.setdefault("MUJOCO_GL", "egl")

from ppsmm.registry import TASKS  # noqa: E402
from ppsmm.envs import make_task as make  # noqa: E402
from tasks.tabletop import TableTopTask, TaskConfig  # noqa: E402
from tasks import marble, mug, phone, suite  # noqa: F401,E402  (registrations)
from tasks.suite import PRETRAIN_TASKS  # noqa: E402
from tasks.gym_envs import gym_ids, register_gym_envs  # noqa: E402

register_gym_envs()  # gymnasium 1.4 reads no entry points: `import tasks` (or an id "tasks:ppsmm/...") registers

__all__ = ["PRETRAIN_TASKS", "TASKS", "TableTopTask", "TaskConfig", "gym_ids", "make", "register_gym_envs"]
