"""Point-cloud encoder: the DP3 PointNet (per-point MLP, max-pool over points, projection)."""
from __future__ import annotations

from typing import ClassVar

import torch
from torch import nn

from encoders._common import require, seeded_generator
from ppsmm.encoder import SensorEncoder
from ppsmm.registry import ENCODERS

# Per-point MLP widths of DP3's encoder (Ze et al., "3D Diffusion Policy", 2024): 3 -> 64 -> 128 -> 256.
POINT_MLP_WIDTHS = (64, 128, 256)


def _point_mlp(in_channels: int) -> nn.Sequential:
    # LayerNorm per point (not BatchNorm over the batch): each sample's feature depends only on its own points.
    layers: list[nn.Module] = []
    for width in POINT_MLP_WIDTHS:
        # In place: LayerNorm's backward needs its input, not its output, so the ReLU may overwrite the output.
        layers += [nn.Linear(in_channels, width), nn.LayerNorm(width), nn.ReLU(inplace=True)]
        in_channels = width
    return nn.Sequential(*layers)


@ENCODERS.register("pointcloud")
class PointCloudEncoder(SensorEncoder):
    """PointNet over world-frame points `(B, N, 3)` XYZ or `(B, N, 6)` XYZ+RGB -> `(B, out_dim)`.

    Invariant to the order of the points: a shared per-point MLP followed by a max over the N axis. Points stay in
    the world frame (no per-cloud centring), because where a marble lies on the table is the information the proxy
    needs (docs/design.md section 2, Marble).
    """

    input_dtypes: ClassVar[tuple[torch.dtype, ...]] = (torch.float32,)
    # Apply the last ReLU after the max over points (exact, see `forward`); off, the step benchmark
    # (`python -m ppsmm.benchmarks.train_step --task marble`) times the textbook order beside it.
    pool_before_last_relu: ClassVar[bool] = True
    cpu_speedups: ClassVar[tuple[str, ...]] = ("pool_before_last_relu",)

    def __init__(self, input_shape: tuple[int, ...], out_dim: int = 128):
        super().__init__(input_shape, out_dim)
        name = type(self).__name__
        require(len(self.input_shape) == 2 and self.input_shape[1] in (3, 6), name, "input_shape",
                "(N, 3) XYZ or (N, 6) XYZ+RGB", self.input_shape)
        require(self.input_shape[0] >= 1, name, "number of points N", ">= 1", self.input_shape[0])
        self.point_mlp = _point_mlp(self.input_shape[1])
        # DP3's projection head: linear + LayerNorm on the pooled global feature.
        self.proj = nn.Sequential(nn.Linear(POINT_MLP_WIDTHS[-1], self.out_dim), nn.LayerNorm(self.out_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """`(B, N, C)` float32 -> `(B, out_dim)`."""
        self.check_input(x, "pointcloud")
        # The last ReLU runs after the max over points: ReLU is monotone, so max_n relu(z_n) = relu(max_n z_n)
        # exactly (and the gradient reaches the same arg-max point), but on (B, 256) instead of (B, N, 256) --
        # PointNet's forward+backward 12-20% faster at 64 x 512 points on one thread.
        if not self.pool_before_last_relu:
            return self.proj(self.point_mlp(x).max(dim=1).values)
        per_point = self.point_mlp[:-1](x)  # (B, N, 256), before the last ReLU
        return self.proj(self.point_mlp[-1](per_point.max(dim=1).values))

    @classmethod
    def example_input_shape(cls) -> tuple[int, ...]:
        """The default cloud: 512 farthest-point-sampled XYZ points (docs/design.md section 2)."""
        return (512, 3)

    def fake_input(self, batch: int, seed: int = 0) -> torch.Tensor:
        """Random points in a 1 m table-top box `(B, N, C)` float32; colour channels (if any) in [0, 1]."""
        points = torch.rand((batch, *self.input_shape), generator=seeded_generator(seed))
        points[..., :2] -= 0.5  # x, y in [-0.5, 0.5] m, z in [0, 1] m
        return points
