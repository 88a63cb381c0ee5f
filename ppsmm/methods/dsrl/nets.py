"""DSRL's networks (Wagenmaker et al. 2025): the latent-noise actor pi^W(w | s), the action critic Q^A(s, a) and
the noise critic Q^W(s, w), over a state encoder that sees the extra modality (the proxy's ObservationEncoder).

DSRL-NA's constants (their robomimic config): noise actions bounded by `action_magnitude = 1.5` through a tanh,
2 critics with a min backup, LayerNorm MLPs, Polyak tau = 0.005, automatic entropy temperature with target 0.
Our MLPs are 256 wide (theirs 2048) to stay near one proxy's size on a CPU.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Mapping

import torch
from torch import nn

from ppsmm.fusion import ObservationEncoder, to_tensors
from ppsmm.layers import mlp
from ppsmm.models.flow_policy import PolicyConfig
from ppsmm.specs import ActionSpec, SensorSpec

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0  # SAC's usual clamp of the Gaussian's log-scale


@dataclass(frozen=True)
class NetConfig:
    """Attributes: hidden (MLP width), layers (hidden layers), critics (ensemble size), action_magnitude (the bound
    on |w|, DSRL-NA robomimic), tau (Polyak rate of the Q^A target), target_entropy (per noise vector)."""

    hidden: int = 256
    layers: int = 2
    critics: int = 2
    action_magnitude: float = 1.5
    tau: float = 0.005
    target_entropy: float = 0.0


class FlatFeatures(nn.Module):
    """Observation dict (anywhere) -> flat features `(B, T * D)` on the module's device (the proxy's encoder:
    RGB, state and the extra sensor)."""

    def __init__(self, specs: Mapping[str, SensorSpec], config: PolicyConfig):
        super().__init__()
        self.tokens = ObservationEncoder(specs, config.encoders, config.keys, config.token_dim, config.encoder_kwargs)
        self.dim = self.tokens.token_count * self.tokens.token_dim

    @property
    def device(self) -> torch.device:
        return self.tokens.key_embedding.device

    def forward(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        return self.tokens(to_tensors(obs, self.device)).flatten(1).float()


class Critics(nn.Module):
    """An ensemble `Q_i(features (B, F), x (B, H, A)) -> (n, B)`."""

    def __init__(self, features: int, chunk: int, config: NetConfig):
        super().__init__()
        self.heads = nn.ModuleList(mlp(features + chunk, config.hidden, config.layers, 1)
                                   for _ in range(config.critics))

    def forward(self, features: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        z = torch.cat([features, x.flatten(1).float().to(features.device)], dim=1)
        return torch.stack([head(z)[:, 0] for head in self.heads])


class NoiseActor(nn.Module):
    """pi^W(w | s): a tanh-squashed Gaussian over the base's initial noise, `w = m * tanh(u)`, `u ~ N(mu, sigma)`."""

    def __init__(self, features: int, action: ActionSpec, config: NetConfig):
        super().__init__()
        self.shape, self.magnitude = (action.horizon, action.dim), config.action_magnitude
        self.net = mlp(features, config.hidden, config.layers, 2 * action.horizon * action.dim)

    def gaussian(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, log_std = self.net(features).chunk(2, dim=-1)
        return mu, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def squash(self, u: torch.Tensor) -> torch.Tensor:
        return (self.magnitude * torch.tanh(u)).reshape(-1, *self.shape)

    def sample(self, features: torch.Tensor, eps: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparametrised `w (B, H, A)` and `log pi(w | s) (B,)`; `eps (B, H, A)` is the standard normal draw
        (fresh if None), so a given noise tensor seeds the sample."""
        mu, log_std = self.gaussian(features)
        eps = torch.randn_like(mu) if eps is None else eps.reshape(mu.shape).to(mu.device, mu.dtype)
        u = mu + log_std.exp() * eps
        log_prob = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        # tanh change of variables, in the stable form log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)).
        log_prob = log_prob - (2 * (math.log(2) - u - nn.functional.softplus(-2 * u))).sum(-1)
        return self.squash(u), log_prob - mu.shape[-1] * math.log(self.magnitude)

    def mean(self, features: torch.Tensor) -> torch.Tensor:
        return self.squash(self.gaussian(features)[0])


class DSRLAgent(nn.Module):
    """Encoder + Q^A (with a Polyak target copy) + Q^W + actor + entropy temperature."""

    def __init__(self, specs: Mapping[str, SensorSpec], proxy: PolicyConfig, action: ActionSpec,
                 config: NetConfig = NetConfig()):
        super().__init__()
        self.config, self.action_spec = config, action
        self.encoder = FlatFeatures(specs, proxy)
        chunk = action.horizon * action.dim
        self.q_action = Critics(self.encoder.dim, chunk, config)
        self.q_noise = Critics(self.encoder.dim, chunk, config)
        self.actor = NoiseActor(self.encoder.dim, action, config)
        self.log_alpha = nn.Parameter(torch.zeros(()))
        self.target_encoder, self.target_q_action = copy.deepcopy(self.encoder), copy.deepcopy(self.q_action)
        for p in [*self.target_encoder.parameters(), *self.target_q_action.parameters()]:
            p.requires_grad_(False)

    @property
    def obs_keys(self) -> list[str]:
        return list(self.encoder.tokens.keys)

    @torch.no_grad()
    def update_targets(self) -> None:
        tau = self.config.tau
        for online, target in ((self.encoder, self.target_encoder), (self.q_action, self.target_q_action)):
            for p, t in zip(online.parameters(), target.parameters()):
                t.lerp_(p, tau)

    def trainable_counts(self) -> dict[str, int]:
        parts = {"encoder": self.encoder, "q_action": self.q_action, "q_noise": self.q_noise, "actor": self.actor}
        counts = {name: sum(p.numel() for p in m.parameters()) for name, m in parts.items()}
        return {**counts, "total": sum(counts.values()) + 1}
