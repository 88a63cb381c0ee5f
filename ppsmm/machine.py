"""The machine a result came from: what, besides the code, the weights and the seed, decides an episode's floats.

Two machines of one kind do not replay each other's episodes bit for bit: the shipped base's 100 evaluation
episodes (Phone, seeds 1000-1099, fp32) recorded on one 2-core cloud CPU came out identical in 93 of 100 on a
second one at the same commit (the bench's `grasps/phone/base` record), while the same machine replays them 100 of
100. An evaluation resumed on another machine would so mix two float paths in one rate, and wall times and
latencies are comparable only within one machine. `float_path` is therefore part of an evaluation's resume key
(`ppsmm.evaluation.eval_key`), and `host` is kept in every bench stage record.

The torch thread count is left out on measurement: the base's velocity field on a batch of 8 random observations
came out bit-identical with 1 and 2 threads on this machine kind.
"""
from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import os
import platform
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ppsmm.precision import precision_name

CPUINFO = Path("/proc/cpuinfo")
UNRECORDED = "not recorded"
"""`describe` of a record from before machines were kept."""


def _cpuinfo(field: str) -> str | None:
    """The first CPU's `field` in `/proc/cpuinfo` (Linux), else None."""
    if CPUINFO.is_file():
        for line in CPUINFO.read_text(errors="replace").splitlines():
            name, _, value = line.partition(":")
            if name.strip() == field and value.strip():
                return value.strip()
    return None


def cpu_model() -> str:
    """The CPU's model name (`/proc/cpuinfo`, else `platform.processor()`, else "unknown")."""
    return _cpuinfo("model name") or platform.processor() or platform.machine() or "unknown"


def cpu_flags_digest() -> str | None:
    """A short digest of the CPU's feature flags. The model name alone can hide a different microarchitecture
    (a cloud CPU may report just "AMD EPYC"), and glibc's libm and numpy pick their kernels by these flags."""
    flags = _cpuinfo("flags")
    return None if flags is None else hashlib.sha256(" ".join(sorted(flags.split())).encode()).hexdigest()[:12]


def _version(package: str) -> str | None:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def _device_name(device: torch.device | str) -> str:
    device = torch.device(device)
    if device.type == "cuda" and torch.cuda.is_available():
        return f"cuda:{torch.cuda.get_device_name(device)}"
    return device.type


@functools.lru_cache(maxsize=None)
def _software() -> dict[str, Any]:
    return {"cpu": cpu_model(), "cpu_flags": cpu_flags_digest(),
            "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "torch": torch.__version__, "numpy": np.__version__, "mujoco": _version("mujoco")}


def float_path(device: torch.device | str = "cpu", bf16: bool = False) -> dict[str, Any]:
    """`{cpu, cpu_flags, cpu_capability, torch, numpy, mujoco, device, precision}`: what an evaluation's floats depend on
    beyond code, weights and seed (the simulator runs on the CPU whatever `device` the networks use). `bf16`: whether
    the networks run under bf16 autocast (`ppsmm.precision.resolve_precision`)."""
    return {**_software(), "device": _device_name(device), "precision": precision_name(device, bf16)}


def host() -> dict[str, Any]:
    """`float_path("cpu")` without the precision, plus the core count: where a stage ran and how big it was."""
    return {**_software(), "cores": os.cpu_count()}


def available_memory() -> int | None:
    """Bytes of memory a new allocation can take now (`MemAvailable` of `/proc/meminfo`), None where unknown."""
    meminfo = Path("/proc/meminfo")
    if not meminfo.is_file():
        return None
    for line in meminfo.read_text().splitlines():
        if line.startswith("MemAvailable:"):
            return int(line.split()[1]) * 1024
    return None


def describe(machine: dict[str, Any] | None) -> str:
    """One line for a report: `"AMD EPYC (AVX2, flags e9d920466de2), 2 cores, torch 2.10.0"`; "not recorded" for
    None."""
    if not machine:
        return UNRECORDED
    cores = f", {machine['cores']} cores" if machine.get("cores") else ""
    device = f", {machine['device']}" if machine.get("device", "cpu") != "cpu" else ""
    return (f"{machine.get('cpu', '?')} ({machine.get('cpu_capability', '?')}, flags {machine.get('cpu_flags', '?')})"
            f"{cores}{device}, torch {machine.get('torch', '?')}")


def same_float_path(a: dict[str, Any] | None, b: dict[str, Any] | None) -> bool | None:
    """Whether two recorded float paths are one (compared on what both record); None when either is unknown."""
    if not a or not b:
        return None
    shared = (set(a) & set(b)) - {"cores"}
    return all(a[k] == b[k] for k in shared)
