"""Floating-point operations of a training step, counted by PyTorch's own operator-level counter.

`torch.utils.flop_counter.FlopCounterMode` adds up the FLOPs of the matrix products, convolutions and attention
kernels an operation dispatches (2 per multiply-add; elementwise work such as norms and activations is not
counted), so the figure is the same on any machine and in any dtype. With `TrainConfig.count_flops`,
`ppsmm.training.train` counts the first step it runs in a process (forward and backward) and records it with the
stage; the bench does so in one-step trainings of each method's configuration in a scratch folder, to compare the
training cost of methods (PPS's two stages against LoRA-MM's) besides their wall time. Not in real trainings: under
the counting mode some operations dispatch differently, so a counted step can differ in the last bits.
"""
from __future__ import annotations

import contextlib
from typing import Iterator

from torch.utils.flop_counter import FlopCounterMode


class StepFlops:
    """`with counter.counting(): ...` counts the operations inside; `total` is their sum (None before)."""

    def __init__(self) -> None:
        self.total: int | None = None

    @contextlib.contextmanager
    def counting(self) -> Iterator[None]:
        mode = FlopCounterMode(display=False)
        with mode:
            yield
        self.total = int(mode.get_total_flops())


def gflops(flops: int | None) -> str:
    """`1.23 GFLOP` for a count, `n/a` for None (a stage trained before steps were counted)."""
    return "n/a" if flops is None else f"{flops / 1e9:.2f} GFLOP"
