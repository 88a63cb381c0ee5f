"""Proprioception encoder: an MLP over the state vector `(B, D)`."""
from __future__ import annotations

from typing import ClassVar

import torch

from encoders._common import require, seeded_generator
from ppsmm.encoder import SensorEncoder
from ppsmm.layers import mlp
from ppsmm.registry import ENCODERS


@ENCODERS.register("state")
class StateEncoder(SensorEncoder):
    """MLP over float32 proprioception `(B, D)` -> `(B, out_dim)`.

    The input is used as given: normalising the state with dataset statistics is the data pipeline's job, so the
    encoder stays data-independent (and the same module serves any task).

    Args:
        input_shape: `(D,)`.
        out_dim: feature width.
        hidden_dim: width of the hidden layers.
        layers: number of hidden layers (Linear + LayerNorm + ReLU each) before the output layer.
    """

    input_dtypes: ClassVar[tuple[torch.dtype, ...]] = (torch.float32,)

    def __init__(self, input_shape: tuple[int, ...], out_dim: int = 128, hidden_dim: int = 128, layers: int = 2):
        super().__init__(input_shape, out_dim)
        name = type(self).__name__
        require(len(self.input_shape) == 1 and self.input_shape[0] >= 1, name, "input_shape", "(D,) with D >= 1",
                self.input_shape)
        require(layers >= 1, name, "layers", ">= 1", layers)
        self.net = mlp(self.input_shape[0], hidden_dim, layers, self.out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """`(B, D)` float32 -> `(B, out_dim)`."""
        self.check_input(x, "state")
        return self.net(x)

    @classmethod
    def example_input_shape(cls) -> tuple[int, ...]:
        """End-effector position (3) + gripper opening (1) + finger velocities: a typical small state."""
        return (7,)

    def fake_input(self, batch: int, seed: int = 0) -> torch.Tensor:
        """Standard-normal states `(B, D)` float32."""
        return torch.randn((batch, *self.input_shape), generator=seeded_generator(seed))
