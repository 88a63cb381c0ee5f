"""The sensor-encoder contract every registered encoder follows (docs/design.md section 3)."""
from __future__ import annotations

from typing import ClassVar

import torch
from torch import nn

from ppsmm.specs import SpecError


class SensorEncoder(nn.Module):
    """Maps one sensor stream `(B, *input_shape)` to a feature `(B, out_dim)` or tokens `(B, T, out_dim)`.

    Subclasses set `input_dtypes` to the dtypes they accept (None: any) and override `output_shape` when they
    emit tokens. Register with `@ENCODERS.register("name")`.
    """

    input_dtypes: ClassVar[tuple[torch.dtype, ...] | None] = None
    # Names of boolean class attributes that each switch on a CPU training speed-up of this encoder (a kernel
    # change, not a maths change); `ppsmm.benchmarks.train_step` turns every registered encoder's off to time the
    # step without them.
    cpu_speedups: ClassVar[tuple[str, ...]] = ()

    def __init__(self, input_shape: tuple[int, ...], out_dim: int = 128):
        super().__init__()
        self.input_shape = tuple(int(s) for s in input_shape)
        self.out_dim = int(out_dim)

    def output_shape(self, input_shape: tuple[int, ...] | None = None) -> tuple[int, ...]:
        """Per-sample output shape, computed without running on data: `(out_dim,)` or `(T, out_dim)`."""
        return (self.out_dim,)

    def is_feature_map(self, x: torch.Tensor) -> bool:
        """True when `x` is an intermediate this encoder computed earlier and accepts in place of its input (a
        frozen backbone's cached features, `ppsmm.feature_cache`); False for ordinary encoders."""
        return False

    def check_input(self, x: torch.Tensor, key: str = "input") -> None:
        """Raise SpecError naming `key`, the expected and the actual shape/dtype."""
        if tuple(x.shape[1:]) != self.input_shape:
            raise SpecError(f"{key}: {type(self).__name__} expects shape (B, {', '.join(map(str, self.input_shape))}),"
                            f" got {tuple(x.shape)}")
        if self.input_dtypes is not None and x.dtype not in self.input_dtypes:
            raise SpecError(f"{key}: {type(self).__name__} expects dtype in "
                            f"{[str(d) for d in self.input_dtypes]}, got {x.dtype}")
