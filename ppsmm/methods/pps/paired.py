"""Both proxies' action experts in one batched call.

The task and reference proxies share an architecture but not weights. `PairedExpert` stacks their weights along a
leading axis of size 2 and runs one batched matmul (`baddbmm`) per linear layer and one attention call over
`2 * B` sequences, instead of two full forward passes. It reads the weights of `ActionExpert` as built by
`ppsmm.models.action_expert` (pre-norm `nn.TransformerEncoderLayer`s with exact GELU) and is checked against it
in tests/test_paired.py.

At small batches the paired call saves the second call's Python and dispatch overhead, which dominates there.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ppsmm.models.action_expert import ActionExpert, time_embedding


def _stack(a: torch.Tensor, b: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    return torch.stack([a.detach(), b.detach()]).to(dtype)


class _Linear:
    """Two linear layers as one `baddbmm`: `(2, N, in) -> (2, N, out)`."""

    def __init__(self, first: nn.Linear | tuple, second: nn.Linear | tuple, dtype: torch.dtype):
        (w1, b1), (w2, b2) = _weight_bias(first), _weight_bias(second)
        self.weight = _stack(w1, w2, dtype).transpose(1, 2).contiguous()  # (2, in, out)
        self.bias = _stack(b1, b2, dtype)[:, None]  # (2, 1, out)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class _Norm:
    """Two LayerNorms: `(2, N, D) -> (2, N, D)`."""

    def __init__(self, first: nn.LayerNorm, second: nn.LayerNorm, dtype: torch.dtype):
        self.eps = first.eps
        self.weight = _stack(first.weight, second.weight, dtype)[:, None]
        self.bias = _stack(first.bias, second.bias, dtype)[:, None]

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return torch.addcmul(self.bias, F.layer_norm(x, x.shape[-1:], eps=self.eps), self.weight)


class _Block:
    """Two pre-norm transformer encoder layers (self-attention + GELU MLP)."""

    def __init__(self, first: nn.TransformerEncoderLayer, second: nn.TransformerEncoderLayer, dtype: torch.dtype):
        attn_a, attn_b = first.self_attn, second.self_attn
        self.heads = attn_a.num_heads
        self.qkv = _Linear((attn_a.in_proj_weight, attn_a.in_proj_bias),
                           (attn_b.in_proj_weight, attn_b.in_proj_bias), dtype)  # rows [q; k; v], heads within
        self.out = _Linear(attn_a.out_proj, attn_b.out_proj, dtype)
        self.norm1, self.norm2 = _Norm(first.norm1, second.norm1, dtype), _Norm(first.norm2, second.norm2, dtype)
        self.up, self.down = _Linear(first.linear1, second.linear1, dtype), _Linear(first.linear2, second.linear2, dtype)

    def __call__(self, h: torch.Tensor, batch: int) -> torch.Tensor:
        """`h (2, B * L, D)` -> `(2, B * L, D)`."""
        pair, rows, d = h.shape
        length, dh = rows // batch, d // self.heads
        qkv = self.qkv(self.norm1(h)).view(pair * batch, length, 3, self.heads, dh).permute(2, 0, 3, 1, 4)
        att = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])  # (2B, heads, L, dh)
        h = h + self.out(att.transpose(1, 2).reshape(pair, rows, d))
        return h + self.down(F.gelu(self.up(self.norm2(h))))


def _weight_bias(layer: nn.Linear | tuple) -> tuple[torch.Tensor, torch.Tensor]:
    return (layer.weight, layer.bias) if isinstance(layer, nn.Linear) else layer


def can_pair(first: ActionExpert, second: ActionExpert) -> bool:
    """Same expert config and chunk shape (always true for PPS: the task proxy is a copy of the reference)."""
    return (first.config == second.config and first.horizon == second.horizon
            and first.action_dim == second.action_dim and first.config.dropout == 0.0)


class PairedExpert:
    """`(x (B, H, A), k (B,), cond (2, B, T, D)) -> v (2, B, H, A)` float32: expert 0 then expert 1.

    A frozen snapshot of the two experts' weights (taken at construction, cast to `dtype`), for inference only.
    """

    def __init__(self, first: ActionExpert, second: ActionExpert, dtype: torch.dtype = torch.float32):
        if not can_pair(first, second):
            raise ValueError(f"paired experts: expected identical configs, got {first.config} and {second.config}")
        self.dtype, self.width, self.horizon = dtype, first.config.width, first.horizon
        self.action_in = _Linear(first.action_in, second.action_in, dtype)
        self.fuse_in = _Linear(first.fuse[0], second.fuse[0], dtype)
        self.fuse_out = _Linear(first.fuse[2], second.fuse[2], dtype)
        self.position = _stack(first.position[0], second.position[0], dtype)[:, None]  # (2, 1, H, D)
        self.blocks = [_Block(a, b, dtype) for a, b in zip(first.blocks.layers, second.blocks.layers)]
        self.norm = _Norm(first.norm, second.norm, dtype)
        self.action_out = _Linear(first.action_out, second.action_out, dtype)

    @torch.no_grad()
    def __call__(self, x: torch.Tensor, k: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        b, h, a = x.shape
        d = self.width
        actions = self.action_in(x.to(self.dtype).reshape(1, b * h, a).expand(2, -1, -1))  # (2, B*H, D)
        t = time_embedding(k, d).to(self.dtype)[:, None].expand(b, h, d).reshape(1, b * h, d).expand(2, -1, -1)
        tokens = self.fuse_out(F.silu(self.fuse_in(torch.cat([actions, t], dim=-1))))
        tokens = tokens.view(2, b, h, d) + self.position
        seq = torch.cat([cond.to(self.dtype), tokens], dim=2)  # (2, B, T + H, D)
        length = seq.shape[2]
        out = seq.reshape(2, b * length, d)
        for block in self.blocks:
            out = block(out, b)
        out = out.view(2, b, length, d)[:, :, -h:].reshape(2, b * h, d)
        return self.action_out(self.norm(out)).view(2, b, h, a).float()
