"""Building a registered task by name: the one way the core reaches a simulator.

The core never imports the test bed's package: `TASKS.get` imports the built-in tasks on first use (and a
plugin's tasks come with its module), so the same call builds Marble, Phone or a user's task.
"""
from __future__ import annotations

import dataclasses
from typing import Any

from ppsmm.registry import TASKS
from ppsmm.specs import SpecError

MAX_SEED = 2**32 - 1
"""the largest episode seed (`ppsmm eval --seed-start`, a gymnasium env's `reset(seed=)`): environments are seeded
through numpy, which takes 32-bit seeds."""


def make_task(name: str, **overrides: Any) -> Any:
    """The registered task `name`, built from its `Config` with `overrides`; an unknown key raises SpecError naming
    it and the valid keys, an unknown task a RegistryError with the close matches.

    >>> task = make_task("marble", image_size=32)
    >>> obs, info = task.reset(seed=0)
    """
    cls = TASKS.get(name)
    valid = [f.name for f in dataclasses.fields(cls.Config)]
    unknown = sorted(set(overrides) - set(valid))
    if unknown:
        raise SpecError(f"unknown config key(s) {unknown} for task {cls.__name__}; valid keys: {valid}")
    return cls(cls.Config(**overrides))


def step_unobserved(env: Any, action: Any) -> tuple[None, float, bool, bool, dict]:
    """`env.step(action)` for a step whose observation nobody reads (an evaluation step inside a chunk: a policy
    reads only each chunk's first observation). A task with `skips_observations` steps without rendering, its
    sensor streams advanced as observing would advance them, so the episode is the same bit for bit; any other env
    steps as usual. Returns `(None, reward, terminated, truncated, info)`."""
    if getattr(env, "skips_observations", False):
        return env.step(action, observe=False)
    _, reward, terminated, truncated, info = env.step(action)
    return None, reward, terminated, truncated, info
