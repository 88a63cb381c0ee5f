"""A flow-matching policy over the shared observation interface: encoders -> tokens -> action expert -> velocity.

The same class is the base (RGB + state + instruction) and every proxy (any sensors, no instruction); only the
config differs. Velocities live in the *normalised* action space of the base (see `ActionNormalizer`), which is the
shared action representation assumption (A1) asks for.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import torch
from torch import nn

from ppsmm.fusion import DEFAULT_ENCODERS, ObservationEncoder, to_tensors
from ppsmm.layers import merged_state_dict
from ppsmm.models.action_expert import MAX_WIDTH, ActionExpert, ExpertConfig
from ppsmm.registry import ENCODERS
from ppsmm.specs import ActionSpec, FlowSchedule, SensorSpec, SpecError

Observation = Mapping[str, torch.Tensor]


@dataclass(frozen=True)
class PolicyConfig:
    """Attributes:
        encoders: modality or `modality/name` key -> encoder name (key entries win).
        keys: sensor keys to condition on (None: every key of the specs with an encoder).
        token_dim: width of the conditioning and action tokens.
        expert: the transformer action expert.
        use_instruction: add a frozen-MiniLM instruction token (the base; proxies are single-task, paper Sec. 4.2).
        encoder_kwargs: modality or key -> encoder options.
    """

    encoders: Mapping[str, str] = field(default_factory=lambda: dict(DEFAULT_ENCODERS))
    keys: tuple[str, ...] | None = None
    token_dim: int = 128
    expert: ExpertConfig = ExpertConfig()
    use_instruction: bool = False
    encoder_kwargs: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if isinstance(self.token_dim, bool) or not isinstance(self.token_dim, int) or not 1 <= self.token_dim <= MAX_WIDTH:
            raise ValueError(f"token_dim: expected an integer from 1 to {MAX_WIDTH}, got {self.token_dim!r}")

    def check(self) -> "PolicyConfig":
        """The checks across fields (each field checks its own range when set, so `--set` may change width and
        heads in either order): the expert's width is the token width, and its heads divide it."""
        if self.expert.width != self.token_dim:
            raise SpecError(f"policy config: expert.width must equal token_dim, got {self.expert.width} vs "
                            f"{self.token_dim}")
        if self.token_dim % self.expert.heads:
            raise SpecError(f"policy config: expert.heads must divide token_dim ({self.token_dim}), got "
                            f"{self.expert.heads}")
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "PolicyConfig":
        d = dict(d)
        d["expert"] = ExpertConfig(**d.get("expert", {}))
        d["keys"] = tuple(d["keys"]) if d.get("keys") is not None else None
        return cls(**d)


class ActionNormalizer(nn.Module):
    """Affine map between physical actions `(..., A)` and the normalised representation the flow runs in."""

    def __init__(self, mean: torch.Tensor, std: torch.Tensor):
        super().__init__()
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32).clone())
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32).clamp_min(1e-6).clone())

    def normalize(self, a: torch.Tensor) -> torch.Tensor:
        return (a - self.mean) / self.std

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.std + self.mean


class FlowPolicy(nn.Module):
    """`condition(obs, instruction) -> cond (B, T, D)`, then `velocity(x (B, H, A), k (B,), cond) -> (B, H, A)`.

    Encoding once per chunk and reusing `cond` across the denoising steps halves the cost of a chunk
    (docs/design.md section 5). Inputs may live anywhere (training batches are built on the CPU from numpy): both
    methods move them to the module's device, and their outputs are on that device.
    """

    def __init__(self, specs: Mapping[str, SensorSpec], action_spec: ActionSpec, config: PolicyConfig,
                 schedule: FlowSchedule = FlowSchedule()):
        super().__init__()
        config.check()
        self.config, self.action_spec, self.schedule = config, action_spec, schedule
        self.obs_encoder = ObservationEncoder(specs, config.encoders, config.keys, config.token_dim,
                                              config.encoder_kwargs)
        self.specs = dict(self.obs_encoder.specs)
        self.instruction_encoder = ENCODERS.get("text")((), out_dim=config.token_dim) if config.use_instruction else None
        self.expert = ActionExpert(action_spec.dim, action_spec.horizon, config.expert)

    @property
    def device(self) -> torch.device:
        """Where the module's parameters are (read from one of them: cheap enough for every call)."""
        return self.obs_encoder.key_embedding.device

    def condition(self, obs: Observation, instruction: Sequence[str] | None = None) -> torch.Tensor:
        """Batched observation tensors or arrays (and B instruction strings for the base) -> tokens `(B, T, D)`."""
        tokens = self.obs_encoder(to_tensors(obs, self.device))
        if self.instruction_encoder is not None:
            if instruction is None or len(instruction) != tokens.shape[0]:
                got = None if instruction is None else len(instruction)
                raise SpecError(f"instruction: expected {tokens.shape[0]} strings, got {got}")
            tokens = torch.cat([tokens, self.instruction_encoder(list(instruction))[:, None].to(tokens.dtype)], 1)
        return tokens

    def velocity(self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        if tuple(x.shape[1:]) != (self.action_spec.horizon, self.action_spec.dim):
            raise SpecError(f"x: expected (B, {self.action_spec.horizon}, {self.action_spec.dim}), got {tuple(x.shape)}")
        device = cond.device
        return self.expert(x.to(device), k.to(device), cond)

    def trainable_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters() if p.requires_grad)

    def saved_state(self) -> dict[str, torch.Tensor]:
        """What a save or a snapshot of this policy holds (`ppsmm.checkpoint.saved_state`): the weights a plain
        FlowPolicy of the same config loads. A parametrized weight (PPS's low-rank task delta,
        `ppsmm.methods.pps.recipes`) is saved as its value `W + scale B A`, the very tensor its forward uses, so the
        loaded policy's velocities are the trained one's; without parametrizations this is `state_dict()`. A resume
        checkpoint keeps `state_dict()` itself (W, A and B), from which training continues."""
        return merged_state_dict(self)
