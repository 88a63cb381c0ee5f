"""The PPS steering rule (paper Eq. 4): `v_pps = v_base + gamma * (v_task - v_ref)` at every denoising step, and
steering schedules: gamma as a function of the flow time k, `gamma * w(k)` (constant `w = 1` is the paper's rule).

Guidance applied only inside an interval of noise levels is a known remedy in diffusion guidance; here the mode
(which phone, which marble) is chosen at high noise and the grasp refined at low noise. Measured once on Phone
(docs/design.md section 6): gamma 1.0 only while k >= 0.5 kept the base's grasps (no phone lifted 11 against 35
for gamma 0.4 at every step) and raised success 34 -> 45%.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import torch

from ppsmm.flow import VelocityFn
from ppsmm.registry import Registry

PairFn = Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
"""`pair_fn(x, k) -> (v_task, v_ref)`: both proxies in one (batched) call."""

DEFAULT_STEERING_STRENGTH = 0.4  # paper App. "Control and Sampling Setup": fixed gamma = 0.4 for every task


def check_strength(gamma: float) -> float:
    """gamma >= 0 (paper Eq. 1: the ratio is raised to a non-negative power)."""
    if not isinstance(gamma, (int, float)) or gamma != gamma or gamma == float("inf") or gamma < 0:
        raise ValueError(f"steering strength gamma must be a finite number >= 0, got {gamma!r}")
    return float(gamma)


def steered_velocity(v_base: torch.Tensor, v_task: torch.Tensor, v_ref: torch.Tensor, gamma: float) -> torch.Tensor:
    """`v_base + gamma * (v_task - v_ref)`; all `(B, H, A)`. Exactly `v_base` when gamma = 0 or v_task == v_ref."""
    if not v_base.shape == v_task.shape == v_ref.shape:
        raise ValueError(f"velocity shapes differ: base {tuple(v_base.shape)}, task {tuple(v_task.shape)}, "
                         f"ref {tuple(v_ref.shape)}")
    if not v_base.device == v_task.device == v_ref.device:  # a proxy left on another device than the sampler's
        raise ValueError(f"velocity devices differ: base {v_base.device}, task {v_task.device}, ref {v_ref.device}")
    return v_base + gamma * (v_task - v_ref)


# ----- steering schedules: w(k) in [0, 1] scales gamma at flow time k (k = 1 noise, k = 0 the clean chunk)

STEERING_SCHEDULES = Registry("steering schedule")


@STEERING_SCHEDULES.register("constant")
@dataclass(frozen=True)
class Constant:
    """`w(k) = 1`: gamma at every denoising step (paper Eq. 4)."""

    def __call__(self, k: float) -> float:
        return 1.0


@STEERING_SCHEDULES.register("interval")
@dataclass(frozen=True)
class Interval:
    """`w(k) = 1` for `low <= k <= high`, else 0: steering only inside an interval of noise levels
    (`interval:0.5,1`: the first half of the denoising steps, where the mode is chosen)."""

    low: float = 0.5
    high: float = 1.0

    def __post_init__(self) -> None:
        _check_interval("interval", self.low, self.high)

    def __call__(self, k: float) -> float:
        return 1.0 if self.low <= k <= self.high else 0.0


@STEERING_SCHEDULES.register("ramp")
@dataclass(frozen=True)
class Ramp:
    """`w(k)` rising linearly from 0 at `k = low` to 1 at `k = high` (0 below, 1 above): strong steering at high
    noise fading out towards the clean chunk."""

    low: float = 0.3
    high: float = 0.7

    def __post_init__(self) -> None:
        _check_interval("ramp", self.low, self.high)
        if self.high == self.low:
            raise ValueError(f"steering schedule ramp: expected low < high, got {self.low} and {self.high}")

    def __call__(self, k: float) -> float:
        return min(max((k - self.low) / (self.high - self.low), 0.0), 1.0)


def _check_interval(name: str, low: float, high: float) -> None:
    if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in (low, high)) or not 0 <= low <= high <= 1:
        raise ValueError(f"steering schedule {name}: expected 0 <= low <= high <= 1, got {low} and {high}")


def parse_schedule(spec: str) -> Callable[[float], float]:
    """`"constant"`, `"interval:0.5,1"`, `"ramp:0.3,0.7"` -> the schedule (its arguments are its fields in order);
    an unknown name lists the registered ones, bad arguments are a ValueError naming the spec."""
    if not isinstance(spec, str) or not spec:
        raise ValueError(f"steering schedule: expected NAME or NAME:a,b, got {spec!r}")
    name, _, args = spec.partition(":")
    cls = STEERING_SCHEDULES.get(name)
    try:
        values = [float(a) for a in args.split(",")] if args else []
        return cls(*values)
    except (TypeError, ValueError) as err:
        raise ValueError(f"steering schedule {spec!r}: {err}") from None


def steer(base_fn: VelocityFn, task_fn: VelocityFn, ref_fn: VelocityFn, gamma: float,
          schedule: str = "constant") -> VelocityFn:
    """The steered velocity function for `ppsmm.flow.sample`, from three velocity functions."""
    return steer_pair(base_fn, lambda x, k: (task_fn(x, k), ref_fn(x, k)), gamma, schedule)


def steer_pair(base_fn: VelocityFn, pair_fn: PairFn, gamma: float,
               schedule: str | Callable[[float], float] = "constant") -> VelocityFn:
    """As `steer`, with both proxies evaluated by one `pair_fn(x, k) -> (v_task, v_ref)` call. With a schedule (a
    spec, or one `parse_schedule` made), step k is steered with `gamma * w(k)`; a step where `w(k) = 0` is the
    base's own velocity, bit for bit, and calls no proxy (the sampler's k is one value for the whole batch)."""
    gamma = check_strength(gamma)
    weight = parse_schedule(schedule) if isinstance(schedule, str) else schedule
    if gamma == 0:
        return base_fn  # the base sampler itself: no proxy calls, bit for bit
    if isinstance(weight, Constant):  # the paper's rule: k is never read back (no device sync per step)
        def constant(x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
            v_task, v_ref = pair_fn(x, k)
            return steered_velocity(base_fn(x, k), v_task, v_ref, gamma)

        return constant

    def velocity(x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        w = weight(float(k.reshape(-1)[0]))
        if w == 0:
            return base_fn(x, k)
        v_task, v_ref = pair_fn(x, k)
        return steered_velocity(base_fn(x, k), v_task, v_ref, gamma * w)

    return velocity
