"""Where and in what precision the networks run: the one bf16 autocast helper for every forward pass that may run
in reduced precision (base, proxies, training), and the `--device cpu|cuda|auto` choice of the commands."""
from __future__ import annotations

import contextlib
from typing import ContextManager

import torch

DEVICE_CHOICES = ("auto", "cpu", "cuda")


def autocast(device: torch.device | str, enabled: bool = True) -> ContextManager:
    """bf16 autocast on `device` (a tensor's device, or "cpu" / "cuda"), or a no-op when `enabled` is False.

    bf16 rather than fp16: the same exponent range as float32, so no loss scaling (DESIGN.md section 5 measures
    its inference speed-up on CPU).
    """
    if not enabled:
        return contextlib.nullcontext()
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16)


def resolve_device(choice: str | torch.device | None) -> torch.device:
    """The device a `--device` value names: "auto" (or None) is cuda when a GPU is visible, else cpu; "cuda" or
    "cuda:N" must exist. An unknown name or an absent GPU is a ValueError naming the value and what was expected."""
    text = "auto" if choice is None else str(choice)
    if text == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(text)
    except RuntimeError:
        device = None
    if device is None or device.type not in DEVICE_CHOICES:
        raise ValueError(f"--device: expected one of {', '.join(DEVICE_CHOICES)} (or cuda:N), got {text!r}")
    if device.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise ValueError(f"--device {text}: CUDA is not available on this machine (torch {torch.__version__}, "
                             f"built with CUDA {torch.version.cuda or 'none'}); use --device cpu or auto")
        if device.index is not None and device.index >= count:
            raise ValueError(f"--device {text}: expected a GPU index below {count}, got {device.index}")
    return device


def module_device(module: torch.nn.Module) -> torch.device:
    """The device of a module's first parameter or buffer (cpu for a module that holds neither)."""
    for tensor in (*module.parameters(), *module.buffers()):
        return tensor.device
    return torch.device("cpu")
