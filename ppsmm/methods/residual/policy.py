"""Residual baseline (paper Sec. 5 "Residual", App. "Implementation Details"): the proxy architecture, additionally
given the base's predicted chunk through an extra action encoder, learning a correction on top of it.

Target: a flow over the residual `r = a_demo - a_base` that starts at `r = 0`, i.e. the linear path
`x_k = k * a_base + (1 - k) * a_demo` from the base chunk (k = 1) to the demo chunk (k = 0), velocity target
`u = a_base - a_demo`. Why this target and not a noise-to-residual flow:
- a zero velocity (zero correction) returns the base chunk exactly, the residual-policy contract (Silver et al.
  2018; Policy Decorator, Yuan et al. 2025): the correction is applied "after the base has sampled a clean action"
  (paper Sec. 5), and nothing else moves the base's sample;
- the chunk's only randomness is the base's own initial noise (the episode noise every method sees), so the
  comparison with the other methods stays on identical noise;
- it keeps the proxy's flow-matching head, Beta(1.5, 1) time sampling and the K-step Euler sampler, so the
  architecture and training budget are the Specialist's plus the action encoder.
"""
from __future__ import annotations

from typing import Mapping

import numpy as np
import torch
from torch import nn

from ppsmm.augment import NO_AUGMENTATION, AugmentConfig, augment
from ppsmm import flow
from ppsmm.bases.interface import BasePolicy
from ppsmm.data import DemoData
from ppsmm.distributed import shard
from ppsmm.fusion import to_tensors
from ppsmm.methods.shared import action_batch, masked_mse, observation_batch, random_frames
from ppsmm.models.flow_policy import ActionNormalizer, FlowPolicy
from ppsmm.policies import ChunkPolicy, Obs, policy_device
from ppsmm.precision import autocast
from ppsmm.specs import SpecError
from ppsmm.training import LossFn


class ChunkEncoder(nn.Module):
    """The extra action encoder: base chunk `(B, H, A)` -> one conditioning token per action step `(B, H, D)`."""

    def __init__(self, action_dim: int, horizon: int, width: int):
        super().__init__()
        self.horizon, self.action_dim = horizon, action_dim
        self.net = nn.Sequential(nn.Linear(action_dim, width), nn.SiLU(), nn.Linear(width, width))
        self.position = nn.Parameter(0.02 * torch.randn(1, horizon, width))  # which step of the base chunk

    def forward(self, chunk: torch.Tensor) -> torch.Tensor:
        if tuple(chunk.shape[1:]) != (self.horizon, self.action_dim):
            raise SpecError(f"base chunk: expected (B, {self.horizon}, {self.action_dim}), got {tuple(chunk.shape)}")
        return self.net(chunk) + self.position


class ResidualPolicy(nn.Module):
    """`condition(obs, base_chunk) -> (B, T + H, D)` (observation tokens, then base-chunk tokens), then the proxy's
    `velocity(x, k, cond)` along the base-chunk -> demo-chunk path."""

    def __init__(self, proxy: FlowPolicy):
        super().__init__()
        spec = proxy.action_spec
        self.proxy = proxy
        self.chunk_encoder = ChunkEncoder(spec.dim, spec.horizon, proxy.config.token_dim)

    @property
    def obs_keys(self) -> list[str]:
        return list(self.proxy.obs_encoder.keys)

    def condition(self, obs: Mapping[str, torch.Tensor], base_chunk: torch.Tensor) -> torch.Tensor:
        """Observations and the base chunk (anywhere) -> tokens `(B, T + H, D)` on the module's device."""
        tokens = self.proxy.condition(obs)
        chunk = base_chunk.to(tokens.device, tokens.dtype)
        return torch.cat([tokens, self.chunk_encoder(chunk).to(tokens.dtype)], dim=1)

    def velocity(self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.proxy.velocity(x, k, cond)

    def correct(self, base_chunk: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """Integrate from the base chunk `(B, H, A)` (k = 1) to the corrected chunk (k = 0), normalised, on the
        device of `cond`."""
        steps = self.proxy.schedule.denoising_steps
        return flow.sample(lambda x, k: self.velocity(x, k, cond).float(), base_chunk.to(cond.device).float(), steps)


def residual_loss(policy: ResidualPolicy, data: DemoData, base_chunks: torch.Tensor, batch: int,
                  normalizer: ActionNormalizer, augmentation: AugmentConfig = NO_AUGMENTATION) -> LossFn:
    """`||v(x_k, k, o, a_base) - (a_base - a_demo)||^2` on `x_k = k a_base + (1 - k) a_demo`, k ~ Beta(1.5, 1)
    (pi0), steps past an episode's end masked. `base_chunks (N, H, A)`: the base's cached chunk per demo frame."""
    horizon = policy.proxy.action_spec.horizon

    def loss_fn(step: int, g: torch.Generator):
        idx = random_frames(data, batch, g)
        a_demo, valid = action_batch(data, idx, horizon, normalizer)
        a_base = base_chunks[torch.from_numpy(idx)].float()
        k = flow.sample_time(len(idx), g)
        # Under torchrun each rank keeps its slice of the global batch (`ppsmm.distributed`; alone: all of it).
        idx, a_demo, valid, a_base, k = shard(idx), shard(a_demo), shard(valid), shard(a_base), shard(k)
        cond = policy.condition(augment(observation_batch(data, idx, policy.obs_keys), augmentation, g), a_base)
        # flow.noise_actions / velocity_target with the base chunk in the place of eps: the bridge path above.
        pred = policy.velocity(flow.noise_actions(a_demo, a_base, k), k, cond)
        return masked_mse(pred, flow.velocity_target(a_demo, a_base), valid), {}

    return loss_fn


class ResidualOnBase(ChunkPolicy):
    """The base samples its chunk from the episode noise; the residual policy corrects it, on `device` (default:
    where the base runs)."""

    def __init__(self, base: BasePolicy, instruction: str, policy: ResidualPolicy, bf16: bool | None = None,
                 device: torch.device | str | None = None):
        self.device = policy_device(base, device)
        self.base, self.instruction, self.bf16 = base, instruction, base.bf16 if bf16 is None else bf16
        self.policy = policy.to(self.device).eval()
        self.action_spec = base.action_spec

    @torch.no_grad()
    def act(self, obs: Obs, noise: torch.Tensor) -> np.ndarray:
        a_base = self.base.sample(obs, [self.instruction] * noise.shape[0], noise)
        with autocast(self.device, self.bf16):
            cond = self.policy.condition(to_tensors(obs, keys=self.policy.obs_keys), a_base)
            x = self.policy.correct(a_base, cond)
        return self.base.to_physical(x.cpu()).numpy()
