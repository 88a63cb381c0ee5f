"""Gymnasium spaces of a task's declared sensors: one place, so a task's own `observation_space` and the
`tasks.gym_envs` environments describe a sensor alike."""
from __future__ import annotations

import gymnasium as gym
import numpy as np

from ppsmm.specs import SensorSpec, SpecError


def sensor_space(spec: SensorSpec) -> gym.spaces.Space:
    """The space of one frame of `spec`: a Box of its shape and dtype over the dtype's whole range (uint8 cameras
    0-255, floats unbounded), MultiBinary for a bool sensor.

    Raises:
        SpecError: a dtype that is not numeric or bool.
    """
    dtype = np.dtype(spec.dtype)
    if dtype.kind == "b":
        return gym.spaces.MultiBinary(spec.shape)
    if dtype.kind in "iu":
        info = np.iinfo(dtype)
        return gym.spaces.Box(info.min, info.max, spec.shape, dtype)
    if dtype.kind == "f":
        return gym.spaces.Box(-np.inf, np.inf, spec.shape, dtype)
    raise SpecError(f"sensor of modality {spec.modality!r}: expected a numeric or bool dtype for a gymnasium space, "
                    f"got {spec.dtype!r}")
