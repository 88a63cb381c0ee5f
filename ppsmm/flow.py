"""Flow matching on the linear path (paper Sec. 3): `x_k = k*eps + (1-k)*a`, k=1 noise, k=0 clean action.

Pure tensor functions; shapes: actions `(B, H, A)`, times `(B,)`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

VelocityFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""`velocity_fn(x, k) -> v` with x, v: `(B, H, A)` and k: `(B,)`."""

# pi0 convention (paper App. "Training Hyperparameters"): k ~ Beta(1.5, 1), shifted off zero.
TIME_BETA_ALPHA = 1.5
TIME_MIN = 0.001


def noise_actions(actions: torch.Tensor, eps: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """`x_k = k*eps + (1-k)*a` for actions and eps `(B, H, A)` and k `(B,)`."""
    kk = k.reshape(-1, *([1] * (actions.dim() - 1)))
    return kk * eps + (1 - kk) * actions


def velocity_target(actions: torch.Tensor, eps: torch.Tensor) -> torch.Tensor:
    """Flow-matching target `u = eps - a` (d x_k / dk on the linear path)."""
    return eps - actions


def sample_time(batch: int, generator: torch.Generator | None = None, device: torch.device | str = "cpu") -> torch.Tensor:
    """Training times `k ~ Beta(1.5, 1) * 0.999 + 0.001`, shape `(B,)`.

    Beta(a, 1) has CDF x^a, so `U^(1/a)` samples it exactly and honours `generator`.
    """
    u = torch.rand(batch, generator=generator, device=device)
    return u.pow(1.0 / TIME_BETA_ALPHA) * (1 - TIME_MIN) + TIME_MIN


def time_grid(batch: int, steps: int = 10, jitter: bool = False, generator: torch.Generator | None = None) -> torch.Tensor:
    """Sampler times `(B, steps + 1)` from 1 down to 0.

    Without jitter it is the uniform Euler grid `1, 1 - 1/K, ..., 0`. With jitter, the `K` visited times are drawn
    one uniformly inside each of the K bins (the authors' on-policy distillation, docs/design.md section 1), the end point
    stays 0, so the path visits states off the exact inference grid.
    """
    grid = torch.linspace(1.0, 0.0, steps + 1).expand(batch, steps + 1).clone()
    if jitter:
        u = torch.rand(batch, steps, generator=generator)
        grid[:, :steps] = grid[:, :steps] - u / steps  # bin i is (1 - (i+1)/K, 1 - i/K]
        grid[:, 0] = 1.0  # start from pure noise
    return grid


@dataclass
class Trajectory:
    """States visited by the sampler: `x` and `v` are `(K, B, H, A)`, `k` is `(K, B)`; `actions` is `(B, H, A)`."""

    x: torch.Tensor
    k: torch.Tensor
    v: torch.Tensor
    actions: torch.Tensor


def sample(velocity_fn: VelocityFn, noise: torch.Tensor, steps: int = 10, times: torch.Tensor | None = None) -> torch.Tensor:
    """Euler-integrate `velocity_fn` from k=1 (noise `(B, H, A)`) to k=0; returns the clean chunk `(B, H, A)`."""
    return sample_trajectory(velocity_fn, noise, steps, times, record=False).actions


def sample_trajectory(velocity_fn: VelocityFn, noise: torch.Tensor, steps: int = 10,
                      times: torch.Tensor | None = None, record: bool = True) -> Trajectory:
    """As `sample`, also recording the visited `(x_k, k, v)`. `times` `(B, steps+1)` overrides the uniform grid."""
    if times is None:
        times = time_grid(noise.shape[0], steps).to(noise.device)
    if times.shape != (noise.shape[0], steps + 1):
        raise ValueError(f"times must have shape {(noise.shape[0], steps + 1)}, got {tuple(times.shape)}")
    times = times.to(noise.dtype)
    x, xs, ks, vs = noise, [], [], []
    for i in range(steps):
        k, k_next = times[:, i], times[:, i + 1]
        v = velocity_fn(x, k)
        if record:
            xs.append(x), ks.append(k), vs.append(v)
        x = x + (k_next - k).reshape(-1, *([1] * (x.dim() - 1))) * v
    if not record:
        return Trajectory(noise[:0], times[:0, :0], noise[:0], x)
    return Trajectory(torch.stack(xs), torch.stack(ks), torch.stack(vs), x)
