"""One bf16 autocast helper for every forward pass that may run in reduced precision (base, proxies, training)."""
from __future__ import annotations

import contextlib
from typing import ContextManager

import torch


def autocast(device: torch.device | str, enabled: bool = True) -> ContextManager:
    """bf16 autocast on `device` (a tensor's device, or "cpu" / "cuda"), or a no-op when `enabled` is False.

    bf16 rather than fp16: the same exponent range as float32, so no loss scaling (DESIGN.md section 5 measures
    its inference speed-up on CPU).
    """
    if not enabled:
        return contextlib.nullcontext()
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16)
