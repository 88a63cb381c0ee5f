"""A small transformer action expert predicting the flow-matching velocity of an action chunk.

pi0 convention (paper App. "Network Details"): each noisy action step is fused with a sinusoidal embedding of the
flow time by concatenation followed by an MLP; the action tokens attend to the observation tokens and to each other.
"""
from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.nn.attention import SDPBackend, sdpa_kernel

# On CPU under bf16 autocast PyTorch's default fused attention is slow in the backward pass; the plain MATH kernel
# (same maths) makes the expert's forward + backward about 2x faster there, while in fp32 the default kernel is the
# faster one (`python -m ppsmm.benchmarks.train_step`). Its rounding differs, so it is used only in training mode:
# inference (eval mode, so every evaluation of the shipped base) stays bit-identical. A flag so the benchmark can compare.
CPU_BF16_MATH_ATTENTION = True


def attention_kernel(x: torch.Tensor, training: bool) -> contextlib.AbstractContextManager:
    """The scaled-dot-product attention kernel for tokens `x`: MATH for bf16 training on CPU, else the default."""
    if not (CPU_BF16_MATH_ATTENTION and training and x.device.type == "cpu"):
        return contextlib.nullcontext()  # inference asks nothing more: this runs at every denoising step
    bf16 = x.dtype == torch.bfloat16 or (torch.is_autocast_enabled("cpu")
                                         and torch.get_autocast_dtype("cpu") == torch.bfloat16)
    return sdpa_kernel([SDPBackend.MATH]) if bf16 else contextlib.nullcontext()


MAX_WIDTH = 8192
"""The widest token a config may ask for: a 4-layer expert of this width already holds ~3e9 parameters (12 GB)."""


@dataclass(frozen=True)
class ExpertConfig:
    """Attributes:
        width: token width D.
        depth: transformer layers.
        heads: attention heads.
        mlp_ratio: feed-forward width as a multiple of D.
        dropout: attention/MLP dropout (0: the velocity must be deterministic at inference).
    """

    width: int = 128
    depth: int = 3
    heads: int = 4
    mlp_ratio: int = 4
    dropout: float = 0.0

    def __post_init__(self) -> None:
        for name, top in (("width", MAX_WIDTH), ("depth", 64), ("heads", 64), ("mlp_ratio", 64)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= top:
                raise ValueError(f"expert.{name}: expected an integer from 1 to {top}, got {value!r}")
        if isinstance(self.dropout, bool) or not isinstance(self.dropout, (int, float)) or not 0 <= self.dropout < 1:
            raise ValueError(f"expert.dropout: expected a number in [0, 1), got {self.dropout!r}")


def time_embedding(k: torch.Tensor, dim: int, min_period: float = 4e-3, max_period: float = 4.0) -> torch.Tensor:
    """Sinusoidal embedding of flow times k `(B,)` in [0, 1] -> `(B, dim)`.

    Periods are spaced geometrically from 4e-3 to 4 (the pi0 choice), so both coarse and fine changes of k
    are resolvable.
    """
    fraction = torch.linspace(0.0, 1.0, dim // 2, device=k.device)
    period = min_period * (max_period / min_period) ** fraction
    angles = k.float()[:, None] / period[None] * 2 * math.pi
    return torch.cat([torch.sin(angles), torch.cos(angles)], dim=-1)


class ActionExpert(nn.Module):
    """`forward(x (B, H, A), k (B,), cond (B, T, D)) -> v (B, H, A)`."""

    def __init__(self, action_dim: int, horizon: int, config: ExpertConfig = ExpertConfig()):
        super().__init__()
        d = config.width
        self.config, self.action_dim, self.horizon = config, action_dim, horizon
        self.action_in = nn.Linear(action_dim, d)
        self.fuse = nn.Sequential(nn.Linear(2 * d, d), nn.SiLU(), nn.Linear(d, d))  # concat(action, time) -> MLP
        self.position = nn.Parameter(torch.randn(1, horizon, d) * 0.02)
        layer = nn.TransformerEncoderLayer(d, config.heads, d * config.mlp_ratio, config.dropout,
                                           activation="gelu", batch_first=True, norm_first=True)
        self.blocks = nn.TransformerEncoder(layer, config.depth, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d)
        self.action_out = nn.Linear(d, action_dim)

    def forward(self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        b, h, _ = x.shape
        t = time_embedding(k, self.config.width).to(x.dtype)[:, None].expand(b, h, -1)
        tokens = self.fuse(torch.cat([self.action_in(x), t], dim=-1)) + self.position
        with attention_kernel(tokens, self.training):
            out = self.blocks(torch.cat([cond.to(tokens.dtype), tokens], dim=1))
        return self.action_out(self.norm(out[:, -h:]))
