"""Sensor, action and flow-schedule specs: the shapes where tasks, encoders and policies meet."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np


class SpecError(ValueError):
    """A value or pairing that breaks a spec; the message names the key, the expected and the actual."""


@dataclass(frozen=True)
class SensorSpec:
    """One sensor stream of a task, keyed `modality/name` in the observation dict.

    Attributes:
        modality: the part of the key before the slash (rgb, depth, pointcloud, audio, state, text or a user's).
        shape: per-frame array shape without the batch axis, e.g. (96, 96, 3) for RGB, (N, 3) for a cloud.
        dtype: numpy dtype name, e.g. "uint8" or "float32".
        rate: sample rate in Hz of the underlying stream (the control rate for cameras; 16000 for audio).
    """

    modality: str
    shape: tuple[int, ...]
    dtype: str
    rate: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "shape", tuple(int(s) for s in self.shape))
        np.dtype(self.dtype)  # raises TypeError on an unknown dtype name

    def to_dict(self) -> dict[str, Any]:
        return {"modality": self.modality, "shape": list(self.shape), "dtype": self.dtype, "rate": self.rate}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "SensorSpec":
        return cls(d["modality"], tuple(d["shape"]), d["dtype"], float(d["rate"]))


def modality_of(key: str) -> str:
    """`"rgb/front" -> "rgb"`; a key without a slash is an error."""
    if "/" not in key:
        raise SpecError(f"observation key {key!r} must look like 'modality/name'")
    return key.split("/", 1)[0]


@dataclass(frozen=True)
class ActionSpec:
    """The action chunk every policy produces: `(B, horizon, dim)`.

    Defaults follow the DROID / pi0 setup the paper uses (App. "Control and Sampling Setup"): 15-step chunks,
    the first 8 executed before replanning, at 15 Hz.
    """

    dim: int = 4
    horizon: int = 15
    execute_steps: int = 8
    control_hz: float = 15.0

    def __post_init__(self) -> None:
        if not 0 < self.execute_steps <= self.horizon:
            raise SpecError(f"execute_steps must be in [1, horizon={self.horizon}], got {self.execute_steps}")


@dataclass(frozen=True)
class FlowSchedule:
    """The flow-matching path and sampler: linear path `x_k = k*eps + (1-k)*a`, K Euler steps from k=1 to 0."""

    path: str = "linear"
    denoising_steps: int = 10


def check_compatible(name_a: str, action_a: ActionSpec, schedule_a: FlowSchedule,
                     name_b: str, action_b: ActionSpec, schedule_b: FlowSchedule) -> None:
    """Assumption (A1), paper App. "Velocity Derivation": steering adds velocities, so both sides must share
    the action representation, horizon and flow schedule. Raises SpecError naming both sides."""
    pairs = {
        "action dim": (action_a.dim, action_b.dim),
        "action horizon": (action_a.horizon, action_b.horizon),
        "flow path": (schedule_a.path, schedule_b.path),
        "denoising steps": (schedule_a.denoising_steps, schedule_b.denoising_steps),
    }
    bad = [f"{what}: {name_a}={a!r} vs {name_b}={b!r}" for what, (a, b) in pairs.items() if a != b]
    if bad:
        raise SpecError(f"(A1) {name_a} and {name_b} must share action representation and schedule; " + "; ".join(bad))


def spec_from_dict(cls: type, d: dict[str, Any]) -> Any:
    """Build a frozen spec dataclass from JSON, rejecting unknown keys by name."""
    fields = {f.name for f in dataclasses.fields(cls)}
    unknown = set(d) - fields
    if unknown:
        raise SpecError(f"unknown {cls.__name__} keys {sorted(unknown)}; expected a subset of {sorted(fields)}")
    return cls(**d)
