"""The PPS steering rule (paper Eq. 4): `v_pps = v_base + gamma * (v_task - v_ref)` at every denoising step."""
from __future__ import annotations

from typing import Callable

import torch

from ppsmm.flow import VelocityFn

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


def steer(base_fn: VelocityFn, task_fn: VelocityFn, ref_fn: VelocityFn, gamma: float) -> VelocityFn:
    """The steered velocity function for `ppsmm.flow.sample`, from three velocity functions."""
    return steer_pair(base_fn, lambda x, k: (task_fn(x, k), ref_fn(x, k)), gamma)


def steer_pair(base_fn: VelocityFn, pair_fn: PairFn, gamma: float) -> VelocityFn:
    """As `steer`, with both proxies evaluated by one `pair_fn(x, k) -> (v_task, v_ref)` call."""
    gamma = check_strength(gamma)
    if gamma == 0:
        return base_fn  # the base sampler itself: no proxy calls, bit for bit

    def velocity(x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        v_task, v_ref = pair_fn(x, k)
        return steered_velocity(base_fn(x, k), v_task, v_ref, gamma)

    return velocity
