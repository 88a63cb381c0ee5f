"""Where and in what precision the networks run: the one bf16 autocast helper for every forward pass that may run
in reduced precision (base, proxies, training), and the `--device cpu|cuda|auto` choice of the commands."""
from __future__ import annotations

import contextlib
import functools
import os
from typing import ContextManager

import torch

DEVICE_CHOICES = ("auto", "cpu", "cuda")


PRECISIONS = ("fp32", "bf16", "auto")
DEFAULT_PRECISION = "fp32"
"""Every command's `--precision` default. fp32 gives the same floats on every CPU of a kind and on a served and a
local base alike; bf16 is a speed option a user asks for (`bf16`, or `auto`: bf16 only where it is native).
docs/design.md section 5 says which figures depend on the machine."""
NATIVE_BF16_ENV = "PPSMM_NATIVE_BF16"
"""Set to 1 or 0 to make `native_bf16` answer so for the CPU whatever the hardware: the test suite runs on both
float paths on one machine (`PPSMM_NATIVE_BF16=1 pytest`), and no test depends on which CPU it runs on."""


def native_bf16(device: torch.device | str = "cpu") -> bool:
    """Whether `device`'s hardware computes in bf16 natively: a GPU that supports it, or a CPU with AVX512-BF16
    or AMX (unless `PPSMM_NATIVE_BF16` says otherwise). Elsewhere PyTorch emulates bf16, and autocast costs more
    than it saves: on an idle 2-core AVX2 CPU a frozen-backbone proxy training step took 2,511 ms in bf16 against
    329 ms in fp32, its audio encoder 1,210 against 217 (`python -m ppsmm.benchmarks.train_step --task phone
    --repeats 3`, batch 64, one thread), where on a CPU with AVX512-BF16 bf16 inference was ~2.6x faster than
    fp32 (docs/design.md section 5)."""
    kind = torch.device(device).type
    if kind == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    if kind != "cpu":
        return False
    forced = os.environ.get(NATIVE_BF16_ENV)
    if forced is not None:
        if forced not in ("0", "1"):
            raise ValueError(f"{NATIVE_BF16_ENV}: expected 0 or 1, got {forced!r}")
        return forced == "1"
    return _cpu_has_bf16()


@functools.lru_cache(maxsize=None)
def _cpu_has_bf16() -> bool:
    cpu = torch._C._cpu
    return bool(cpu._is_avx512_bf16_supported() or cpu._is_amx_tile_supported())


def check_precision(choice: str) -> str:
    """`choice` if it is one of `PRECISIONS`, else a ValueError naming `--precision`, the choices and the value."""
    if choice not in PRECISIONS:
        raise ValueError(f"--precision: expected one of {', '.join(PRECISIONS)}, got {choice!r}")
    return choice


def resolve_precision(choice: str | None, device: torch.device | str = "cpu") -> bool:
    """Whether `--precision choice` runs bf16 on `device`: fp32 never, bf16 always (emulated, slowly, where the
    hardware lacks it), auto where `native_bf16`. None is the default, fp32."""
    choice = check_precision(DEFAULT_PRECISION if choice is None else choice)
    return choice == "bf16" or (choice == "auto" and native_bf16(device))


def autocast(device: torch.device | str, enabled: bool = True) -> ContextManager:
    """bf16 autocast on `device` (a tensor's device, or "cpu" / "cuda"), or a no-op when `enabled` is False.

    `enabled` is a resolved precision (`resolve_precision`): the command's `--precision` decides, one policy for
    training and inference, local and served bases, recorded in every key (docs/design.md section 5).
    bf16 rather than fp16: the same exponent range as float32, so no loss scaling.
    """
    if not enabled:
        return contextlib.nullcontext()
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16)


def precision_name(device: torch.device | str | None = None, enabled: bool = False) -> str:
    """"bf16" or "fp32": what a forward that asked for bf16 (`enabled`) runs in."""
    return "bf16" if enabled else "fp32"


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
