"""LoRA-MM (paper App. "Cross-modality Steering"): the base with LoRA adapters plus a new-modality encoder whose
tokens join the base's own conditioning tokens inside its transformer, trained end to end with flow matching.

Only the adapters and the new encoder are trainable, and only they are in `state_dict()`: a run directory never
holds a copy of the base weights, which are read from the base checkpoint (`LoRAMMPolicy.base`).
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
import torch
from torch import nn

from ppsmm import flow
from ppsmm.augment import NO_AUGMENTATION, AugmentConfig, augment
from ppsmm.data import DemoData
from ppsmm.distributed import shard
from ppsmm.fusion import ObservationEncoder, resolve_encoder_kwargs, to_tensors
from ppsmm.methods.lora_mm.lora import add_lora, adapter_count, is_adapter, upgrade_peft_conv_names
from ppsmm.methods.shared import action_batch, masked_mse, observation_batch, random_frames
from ppsmm.models.flow_policy import ActionNormalizer, FlowPolicy
from ppsmm.policies import ChunkPolicy, Obs
from ppsmm.precision import autocast
from ppsmm.specs import SensorSpec, SpecError
from ppsmm.training import LossFn

NEW_ENCODER = "new_encoder."


class LoRAMMPolicy(nn.Module):
    """`condition(obs, instruction) -> [base tokens (B, T, D); new-modality tokens (B, T', D)]`, then the adapted
    base's `velocity(x, k, cond)`.

    Args:
        base: a fresh FlowPolicy loaded from the base checkpoint (adapted in place, weights frozen).
        new_specs: the extra sensors (e.g. `audio/mics`), encoded by an ObservationEncoder restricted to them;
            empty for plain LoRA fine-tuning of the base on its own sensors (the `lora` method, the "tuned" base
            of the velocity-alignment analysis).
        encoders: modality -> encoder name (the proxy's mapping).
        encoder_width: the new encoders' feature width, projected to the base's token width D.
        rank, alpha: LoRA rank and scale numerator (alpha / rank).
        encoder_kwargs: modality or key -> the new encoders' options (the proxy's: the same pretrained, frozen
            backbone the proxies start from, e.g. `suite-bev/front` for Marble's cloud); `out_dim` is
            `encoder_width`.
        adapt_encoders: False -> adapters in the transformer layers only, the base's observation encoders frozen
            as they are (no gradient flows through them: a cheaper step).
    """

    def __init__(self, base: FlowPolicy, new_specs: Mapping[str, SensorSpec], encoders: Mapping[str, str],
                 encoder_width: int, rank: int, alpha: float | None = None,
                 encoder_kwargs: Mapping[str, Mapping[str, Any]] | None = None, adapt_encoders: bool = True):
        super().__init__()
        clash = sorted(set(new_specs) & set(base.specs))
        if clash:
            raise SpecError(f"LoRA-MM new modality: expected sensors the base lacks, got {sorted(new_specs)} "
                            f"(the base already reads {clash})")
        self.base = add_lora(base, rank, alpha, encoders=adapt_encoders)
        self.rank = rank
        options = {k: {**resolve_encoder_kwargs(k, encoder_kwargs or {}), "out_dim": encoder_width} for k in new_specs}
        self.new_encoder = ObservationEncoder(new_specs, encoders, sorted(new_specs), base.config.token_dim,
                                              options) if new_specs else None
        self.action_spec, self.schedule = base.action_spec, base.schedule

    @property
    def obs_keys(self) -> list[str]:
        return list(self.base.obs_encoder.keys) + (list(self.new_encoder.keys) if self.new_encoder else [])

    def condition(self, obs: Mapping[str, torch.Tensor], instruction: Sequence[str]) -> torch.Tensor:
        tokens = self.base.condition({k: obs[k] for k in self.base.obs_encoder.keys}, instruction)
        if self.new_encoder is None:
            return tokens
        extra = self.new_encoder(to_tensors(obs, tokens.device, keys=self.new_encoder.keys))  # where it runs
        return torch.cat([tokens, extra.to(tokens.dtype)], dim=1)

    def velocity(self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.base.velocity(x, k, cond)

    def trainable_counts(self) -> dict[str, int]:
        # a frozen pretrained backbone inside the new encoder is not trained: it is no part of the budget
        encoder = sum(p.numel() for p in self.new_encoder.parameters() if p.requires_grad) if self.new_encoder else 0
        return {"adapters": adapter_count(self.base), "new_encoder": encoder,
                "total": sum(p.numel() for p in self.parameters() if p.requires_grad)}

    # Only the trainable part is state: checkpoints written by ppsmm.training hold no copy of the base.
    def _is_own(self, name: str) -> bool:
        return name.startswith(NEW_ENCODER) or is_adapter(name)

    def state_dict(self, *args: Any, **kwargs: Any) -> dict[str, torch.Tensor]:  # type: ignore[override]
        return {n: t for n, t in super().state_dict(*args, **kwargs).items() if self._is_own(n)}

    @staticmethod
    def upgrade_state(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Adapters of `ppsmm.lora_mm.v1` (peft's conv layers) under today's names (`ppsmm.checkpoint.load_state`)."""
        return upgrade_peft_conv_names(state)

    def load_state_dict(self, state: Mapping[str, torch.Tensor], strict: bool = True, assign: bool = False):
        state = self.upgrade_state(state)
        foreign = sorted(n for n in state if not self._is_own(n))
        if foreign:
            raise SpecError(f"LoRA-MM weights: expected only adapter / new-encoder tensors, got {foreign[:5]}")
        result = super().load_state_dict(state, strict=False, assign=assign)
        missing = sorted(n for n in result.missing_keys if self._is_own(n))
        if strict and (missing or result.unexpected_keys):
            raise SpecError(f"LoRA-MM weights: missing {missing[:5]}, unexpected {result.unexpected_keys[:5]}")
        return result


def lora_mm_loss(policy: LoRAMMPolicy, data: DemoData, batch: int, normalizer: ActionNormalizer,
                 augmentation: AugmentConfig = NO_AUGMENTATION) -> LossFn:
    """Flow matching on the demos (Eq. 6, k ~ Beta(1.5, 1), pi0) with the data's instruction as the base's.

    `augmentation` transforms every observation the adapted policy reads (its RGB through the adapted encoders
    and the new sensor through the new encoder), as the proxy-architecture methods' student observations are:
    LoRA-MM is trained on the same 50 demos and would otherwise memorise their layouts through vision alone.
    Training only; `LoRAMMAlone` never augments."""
    horizon, instruction = policy.action_spec.horizon, data.instruction

    def loss_fn(step: int, g: torch.Generator):
        idx = random_frames(data, batch, g)
        a, valid = action_batch(data, idx, horizon, normalizer)
        eps = torch.randn(a.shape, generator=g)
        k = flow.sample_time(len(idx), g)
        # Under torchrun each rank keeps its slice of the global batch (`ppsmm.distributed`; alone: all of it).
        idx, a, valid, eps, k = shard(idx), shard(a), shard(valid), shard(eps), shard(k)
        obs = augment(observation_batch(data, idx, policy.obs_keys), augmentation, g)
        cond = policy.condition(obs, [instruction] * len(idx))
        pred = policy.velocity(flow.noise_actions(a, eps, k), k, cond)
        return masked_mse(pred, flow.velocity_target(a, eps), valid), {}

    return loss_fn


class LoRAMMAlone(ChunkPolicy):
    """The adapted base with its new encoder, sampled on its own from the episode noise on `device` and mapped to
    physical actions (CPU numpy) by the normaliser the run was trained with."""

    def __init__(self, policy: LoRAMMPolicy, instruction: str, normalizer: ActionNormalizer, bf16: bool = False,
                 device: torch.device | str = "cpu"):
        self.device = torch.device(device)
        self.policy = policy.to(self.device).eval()
        self.instruction, self.normalizer, self.bf16 = instruction, normalizer, bf16
        self.action_spec = policy.action_spec

    @torch.no_grad()
    def act(self, obs: Obs, noise: torch.Tensor) -> np.ndarray:
        with autocast(self.device, self.bf16):
            cond = self.policy.condition(to_tensors(obs, keys=self.policy.obs_keys),
                                         [self.instruction] * noise.shape[0])
            x = flow.sample(lambda x, k: self.policy.velocity(x, k, cond).float(), noise.to(self.device),
                            self.policy.schedule.denoising_steps)
        return self.normalizer.unnormalize(x.float().cpu()).numpy().astype(np.float32)
