"""Chunk policies: every method, the base alone included, maps a batched observation and initial noise to a
physical action chunk. This is the one interface evaluation sees (docs/design.md section 3); each method's own policy
lives in its folder under `ppsmm/methods/`."""
from __future__ import annotations

import abc
from typing import Mapping

import numpy as np
import torch

from ppsmm.bases.interface import BasePolicy
from ppsmm.specs import ActionSpec

Obs = Mapping[str, np.ndarray]


class ChunkPolicy(abc.ABC):
    """`act(obs {key: (B, ...)}, noise (B, H, A)) -> (B, H, A)` physical actions (float32 numpy, on the CPU
    wherever the networks run)."""

    action_spec: ActionSpec
    bf16: bool = False
    """Whether the policy's own networks run under bf16 autocast (`ppsmm.precision`; the command's --precision)."""
    gamma: float | None = None
    """The steering strength of a policy that steers its base (PPS); None for one that does not (the base alone,
    a baseline, a proxy alone), whose evaluation then records no gamma."""

    @abc.abstractmethod
    def act(self, obs: Obs, noise: torch.Tensor) -> np.ndarray: ...


def base_device(base: BasePolicy) -> torch.device:
    """Where a base's network runs (`LocalBase.device`); cpu for a base that does not say (a served base)."""
    device = getattr(base, "device", None)
    return torch.device("cpu") if device is None else torch.device(device)


def policy_device(base: BasePolicy, device: torch.device | str | None) -> torch.device:
    """The device a method's trained networks run on at inference: `device` if given, else the base's."""
    return base_device(base) if device is None else torch.device(device)


class BaseAlone(ChunkPolicy):
    """The frozen base with its own sampler (the `base` method; also the reference every method is timed beside)."""

    def __init__(self, base: BasePolicy, instruction: str):
        self.base, self.instruction, self.action_spec = base, instruction, base.action_spec
        self.bf16 = base.bf16

    @torch.no_grad()
    def act(self, obs: Obs, noise: torch.Tensor) -> np.ndarray:
        x = self.base.sample(obs, [self.instruction] * noise.shape[0], noise)
        return self.base.to_physical(x.cpu()).numpy()
