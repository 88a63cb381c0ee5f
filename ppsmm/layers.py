"""Small network pieces shared by the encoders and the methods (torch only, a contract-level module)."""
from __future__ import annotations

from torch import nn


def mlp(inputs: int, hidden: int, layers: int, outputs: int) -> nn.Sequential:
    """`(..., inputs) -> (..., outputs)`: `layers` hidden blocks of Linear + LayerNorm + ReLU, then a Linear.

    LayerNorm rather than BatchNorm, so a sample's output never depends on the rest of its batch.
    """
    blocks: list[nn.Module] = []
    for _ in range(layers):
        blocks += [nn.Linear(inputs, hidden), nn.LayerNorm(hidden), nn.ReLU()]
        inputs = hidden
    return nn.Sequential(*blocks, nn.Linear(inputs, outputs))
