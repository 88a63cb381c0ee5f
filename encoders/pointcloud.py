"""Point-cloud encoder: the DP3 PointNet (per-point MLP, max-pool over points, projection)."""
from __future__ import annotations

from typing import ClassVar

import torch
from torch import nn

from encoders._common import FrozenBackbone, require, seeded_generator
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
class PointCloudEncoder(FrozenBackbone, SensorEncoder):
    """PointNet over world-frame points `(B, N, 3)` XYZ or `(B, N, 6)` XYZ+RGB -> `(B, out_dim)`.

    Invariant to the order of the points: a shared per-point MLP followed by a max over the N axis. Points stay in
    the world frame (no per-cloud centring), because where a marble lies on the table is the information the proxy
    needs (docs/design.md section 2, Marble).

    Args:
        backbone: start the per-point MLP from pretrained weights: a shipped backbone `NAME/CAMERA`
            (`suite-cloud/front`, made by `ppsmm.cloud_pretraining`) or a `.safetensors` file; None: random.
        freeze_backbone: keep the per-point MLP fixed (no gradients); the projection stays trainable.
    """

    input_dtypes: ClassVar[tuple[torch.dtype, ...]] = (torch.float32,)
    # Apply the last ReLU after the max over points (exact, see `forward`); off, the step benchmark
    # (`python -m ppsmm.benchmarks.train_step --task marble`) times the textbook order beside it.
    pool_before_last_relu: ClassVar[bool] = True
    cpu_speedups: ClassVar[tuple[str, ...]] = ("pool_before_last_relu",)

    def __init__(self, input_shape: tuple[int, ...], out_dim: int = 128, backbone: str | None = None,
                 freeze_backbone: bool = False):
        super().__init__(input_shape, out_dim)
        name = type(self).__name__
        require(len(self.input_shape) == 2 and self.input_shape[1] in (3, 6), name, "input_shape",
                "(N, 3) XYZ or (N, 6) XYZ+RGB", self.input_shape)
        require(self.input_shape[0] >= 1, name, "number of points N", ">= 1", self.input_shape[0])
        self.point_mlp = _point_mlp(self.input_shape[1])
        self.attach_backbone(self.point_mlp, backbone, freeze_backbone)
        # DP3's projection head: linear + LayerNorm on the pooled global feature.
        self.proj = nn.Sequential(nn.Linear(POINT_MLP_WIDTHS[-1], self.out_dim), nn.LayerNorm(self.out_dim))

    @property
    def backbone(self) -> nn.Module:
        """The part a backbone file holds and `freeze_backbone` freezes (the feature cache's name for it)."""
        return self.point_mlp

    def feature_shape(self) -> tuple[int]:
        return (POINT_MLP_WIDTHS[-1],)

    def backbone_features(self, x: torch.Tensor) -> torch.Tensor:
        """The pooled feature `(B, 256)`: what a frozen encoder's cache holds per frame (`ppsmm.feature_cache`)."""
        return self.pooled(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """`(B, N, C)` float32 (or, frozen, its pooled feature `(B, 256)`) -> `(B, out_dim)`."""
        return self.proj(x.float() if self.is_feature_map(x) else self.pooled(x))

    def pooled(self, x: torch.Tensor) -> torch.Tensor:
        """`(B, N, C)` float32 -> the max-pooled per-point feature `(B, 256)`, before the projection."""
        self.check_input(x, "pointcloud")
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.freeze_backbone):
            if not self.pool_before_last_relu:
                return self.point_mlp(x).max(dim=1).values
            # The last ReLU runs after the max over points: ReLU is monotone, so max_n relu(z_n) = relu(max_n z_n)
            # exactly (and the gradient reaches the same arg-max point), but on (B, 256) instead of (B, N, 256) --
            # PointNet's forward+backward 12-20% faster at 64 x 512 points on one thread.
            per_point = self.point_mlp[:-1](x)  # (B, N, 256), before the last ReLU
            return self.point_mlp[-1](per_point.max(dim=1).values)

    @classmethod
    def example_input_shape(cls) -> tuple[int, ...]:
        """The default cloud: 512 farthest-point-sampled XYZ points (docs/design.md section 2)."""
        return (512, 3)

    def fake_input(self, batch: int, seed: int = 0) -> torch.Tensor:
        """Random points in a 1 m table-top box `(B, N, C)` float32; colour channels (if any) in [0, 1]."""
        points = torch.rand((batch, *self.input_shape), generator=seeded_generator(seed))
        points[..., :2] -= 0.5  # x, y in [-0.5, 0.5] m, z in [0, 1] m
        return points
