"""LoRA adapters (Hu et al. 2022) in a frozen FlowPolicy's observation encoders and transformer layers.

What wraps what (measured with peft 0.22 on torch's `nn.TransformerEncoderLayer`):
- `linear1` / `linear2` (the MLP) and the encoders' `nn.Linear`: peft LoRA layers
  (`LoraConfig(target_modules=...)` + `inject_adapter_in_model`), which leave the base weights untouched.
- The attention, `self_attn` (`nn.MultiheadAttention`): its in-projection is one packed parameter and its
  `out_proj` weight is read directly by `F.multi_head_attention_forward`, never through `out_proj.forward`.
  peft's `lora.MultiheadAttention` merges the adapter into the base weights before every forward and subtracts it
  after, so the frozen weights drift by rounding (`(W + dW) - dW != W`); a peft LoRA on `out_proj` alone gets no
  gradient at all. Both are measured in tests/test_baselines.py. The attention therefore gets a low-rank
  parametrization of our own (`ppsmm.layers.LowRankDelta` on `in_proj_weight` and `out_proj.weight`, via
  `torch.nn.utils.parametrize`): the effective weight is `W + (alpha / r) B A`, computed at each access, and `W`
  itself is never written.
- The encoders' `nn.Conv2d`: the same parametrization of the kernel. peft's conv adapter runs a second
  convolution with r output channels (then a 1x1 one) beside the frozen one; at the budget-matched ranks (LoRA-MM
  29, plain LoRA 41 on Phone, against the base encoders' 32-128 channels) that second convolution costs about as
  much as the frozen one. The merged kernel `W + (alpha / r) B A` is the same linear map (tests/test_baselines.py)
  in one convolution: `python -m ppsmm.benchmarks.lora_step` (batch 64, one thread, beside two other processes)
  measured Phone LoRA-MM 1,931 -> 1,676 ms per step (1.15x), plain LoRA 1,781 -> 1,506 ms (1.18x), Marble LoRA-MM
  1.01x (its step is the point-cloud encoder). A and B keep peft's shapes, `(r, in, kh, kw)` and `(out, r, 1, 1)`,
  so adapters saved by peft's conv layers load by renaming (`upgrade_peft_conv_names`).
Adapters start at zero (B = 0), so before training the adapted policy is the base.
"""
from __future__ import annotations

from typing import Mapping

import torch
from torch import nn

from ppsmm.layers import add_low_rank

ATTENTION_WEIGHTS = ("in_proj_weight", "out_proj.weight")


def peft_targets(policy: nn.Module, encoders: bool = True) -> list[str]:
    """Full names of the modules peft wraps: encoder Linear layers (unless `encoders` is False) and the
    transformer MLP linears."""
    names = []
    for name, module in policy.named_modules():
        encoder = encoders and name.startswith("obs_encoder.") and isinstance(module, nn.Linear)
        mlp = name.startswith("expert.blocks.") and name.rsplit(".", 1)[-1] in ("linear1", "linear2")
        if encoder or mlp:
            names.append(name)
    return names


def attention_modules(policy: nn.Module) -> list[tuple[str, nn.MultiheadAttention]]:
    return [(n, m) for n, m in policy.named_modules() if isinstance(m, nn.MultiheadAttention)]


def encoder_convs(policy: nn.Module) -> list[tuple[str, nn.Conv2d]]:
    return [(n, m) for n, m in policy.named_modules() if n.startswith("obs_encoder.") and isinstance(m, nn.Conv2d)]


def _parametrize_attention(attention: nn.MultiheadAttention, rank: int, alpha: float) -> None:
    if not attention._qkv_same_embed_dim:
        raise ValueError("LoRA on attention: expected a packed in-projection (same q/k/v width), got separate ones")
    for owner, name in ((attention, "in_proj_weight"), (attention.out_proj, "weight")):
        add_low_rank(owner, name, rank, alpha)


def add_lora(policy: nn.Module, rank: int, alpha: float | None = None, encoders: bool = True) -> nn.Module:
    """Freeze every weight of `policy`, then add rank-`rank` adapters (scale alpha / r, alpha defaults to r) to
    its encoders (unless `encoders` is False: the observation encoders stay the base's, as openpi's LoRA leaves
    the vision tower frozen) and its transformer layers (see the module docstring). Returns the same module,
    modified in place."""
    from peft import LoraConfig, inject_adapter_in_model  # peft only where LoRA is used (docs/design.md section 3)

    if rank < 1:
        raise ValueError(f"LoRA rank must be >= 1, got {rank}")
    alpha = float(rank if alpha is None else alpha)
    for p in policy.parameters():
        p.requires_grad_(False)
    convs = encoder_convs(policy) if encoders else []  # before peft, which wraps layers in new modules
    targets = peft_targets(policy, encoders)
    if targets:
        inject_adapter_in_model(LoraConfig(r=rank, lora_alpha=alpha, target_modules=targets, lora_dropout=0.0),
                                policy)
    for _, attention in attention_modules(policy):
        _parametrize_attention(attention, rank, alpha)
    for _, conv in convs:
        add_low_rank(conv, "weight", rank, alpha)
    for name, p in policy.named_parameters():
        p.requires_grad_(is_adapter(name))
    return policy


def is_adapter(name: str) -> bool:
    """Adapter parameters are the `lora_A` / `lora_B` ones (peft's and ours)."""
    return ".lora_A" in name or ".lora_B" in name


def adapter_count(policy: nn.Module) -> int:
    return sum(p.numel() for n, p in policy.named_parameters() if is_adapter(n))


def frozen_name(name: str) -> str:
    """The base checkpoint's name of a frozen tensor of an adapted policy (peft's `base_layer.` and
    parametrize's `parametrizations.<w>.original` removed)."""
    name = name.replace(".base_layer", "")
    for weight in ("in_proj_weight", "weight"):
        name = name.replace(f"parametrizations.{weight}.original", weight)
    return name


def frozen_state(policy: nn.Module) -> dict[str, torch.Tensor]:
    """Every non-adapter tensor of an adapted policy under the base checkpoint's names."""
    return {frozen_name(n): t for n, t in policy.state_dict().items() if not is_adapter(n)}


def upgrade_peft_conv_names(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Adapters saved when peft wrapped the encoders' convolutions (`<conv>.lora_A.default.weight`, 4-d) under the
    names of the kernel parametrization (`<conv>.parametrizations.weight.0.lora_A`); the shapes are the same."""
    out = {}
    for name, tensor in state.items():
        for part in ("lora_A", "lora_B"):
            suffix = f".{part}.default.weight"
            if name.endswith(suffix) and tensor.ndim == 4:
                name = name[: -len(suffix)] + f".parametrizations.weight.0.{part}"
        out[name] = tensor
    return out
