"""Small helpers shared by the built-in encoders: input-shape checks at construction and fake inputs for tests."""
from __future__ import annotations

import torch

from ppsmm.specs import SpecError


def require(condition: bool, encoder: str, what: str, expected: str, actual: object) -> None:
    """Raise SpecError `"<encoder>: <what> must be <expected>, got <actual>"` unless `condition` holds."""
    if not condition:
        raise SpecError(f"{encoder}: {what} must be {expected}, got {actual!r}")


def conv_out(size: int, kernel: int, stride: int, padding: int) -> int:
    """Output length of a convolution along one axis (PyTorch's formula, dilation 1)."""
    return (size + 2 * padding - kernel) // stride + 1


def seeded_generator(seed: int) -> torch.Generator:
    """A CPU generator, so fake inputs do not touch (or depend on) the global RNG."""
    return torch.Generator().manual_seed(int(seed))
