"""Where and in what precision the networks run: the one bf16 autocast helper for every forward pass that may run
in reduced precision (base, proxies, training), and the `--device cpu|cuda|auto` choice of the commands."""
from __future__ import annotations

import contextlib
import functools
from typing import ContextManager

import torch

DEVICE_CHOICES = ("auto", "cpu", "cuda")


@functools.lru_cache(maxsize=None)
def native_bf16(device: torch.device | str = "cpu") -> bool:
    """Whether `device`'s hardware computes in bf16 natively: a GPU that supports it, or a CPU with AVX512-BF16
    or AMX. Elsewhere PyTorch emulates bf16, and autocast costs more than it saves: on an idle 2-core AVX2 CPU a
    frozen-backbone proxy training step took 2,511 ms in bf16 against 329 ms in fp32, its audio encoder 1,210
    against 217 (`python -m ppsmm.benchmarks.train_step --task phone --repeats 3`, batch 64, one thread), where on
    a CPU with AVX512-BF16 bf16 inference was ~2.6x faster than fp32 (DESIGN.md section 5)."""
    kind = torch.device(device).type
    if kind == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if kind != "cpu":
        return False
    cpu = torch._C._cpu
    return bool(cpu._is_avx512_bf16_supported() or cpu._is_amx_tile_supported())


def runs_bf16(enabled: bool, device: torch.device | str) -> bool:
    """Whether an inference forward asked for bf16 (`enabled`) runs in it on `device` (only where it is native)."""
    return bool(enabled) and native_bf16(torch.device(device).type)


def autocast(device: torch.device | str, enabled: bool = True, *, only_native: bool = True) -> ContextManager:
    """bf16 autocast on `device` (a tensor's device, or "cpu" / "cuda"), or a no-op when `enabled` is False.

    For inference (`only_native=True`) bf16 is a speed option, so it is also a no-op where the hardware lacks
    native bf16 (`native_bf16`: there fp32 is faster, and within the tolerance bf16 is held to). Training passes
    `only_native=False`: its precision is part of the run's key (`TrainConfig.bf16`, which defaults to
    `native_bf16()`), so what the key says is what runs.

    bf16 rather than fp16: the same exponent range as float32, so no loss scaling (DESIGN.md section 5 measures
    its inference speed-up on CPU).
    """
    if not (runs_bf16(enabled, device) if only_native else enabled):
        return contextlib.nullcontext()
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16)


def precision_name(device: torch.device | str, enabled: bool = True) -> str:
    """"bf16" or "fp32": what an inference forward on `device` asked for bf16 (`enabled`) runs in."""
    return "bf16" if runs_bf16(enabled, device) else "fp32"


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
