"""Chunk policies: every method, the base alone included, maps a batched observation and initial noise to a
physical action chunk. This is the one interface evaluation sees (DESIGN.md section 3); each method's own policy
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
    """`act(obs {key: (B, ...)}, noise (B, H, A)) -> (B, H, A)` physical actions (float32 numpy)."""

    action_spec: ActionSpec

    @abc.abstractmethod
    def act(self, obs: Obs, noise: torch.Tensor) -> np.ndarray: ...


class BaseAlone(ChunkPolicy):
    """The frozen base with its own sampler (the `base` method; also the reference every method is timed beside)."""

    def __init__(self, base: BasePolicy, instruction: str):
        self.base, self.instruction, self.action_spec = base, instruction, base.action_spec

    @torch.no_grad()
    def act(self, obs: Obs, noise: torch.Tensor) -> np.ndarray:
        x = self.base.sample(obs, [self.instruction] * noise.shape[0], noise)
        return self.base.to_physical(x).numpy()
