"""Point-cloud encoder over a bird's-eye height map: points -> a grid of the tallest point per table cell -> a
small conv net -> spatial-softmax keypoints (the RGB encoder's pooling, `encoders.rgb`).

Why: on Marble the DP3 PointNet (`encoders.pointcloud`) gives one max-pooled feature from which no readout fitted on
the 50 demo layouts finds the marbles (7-9 cm off; results/marble-probe), and pretraining it on 12,000 suite frames
with the marbles' positions as a dense target brought a readout only to ~6 cm (results/cloud-backbone). A per-point
MLP on world coordinates must learn what a marble looks like separately at every place on the table, and one
point's coordinates cannot tell a marble from the foot of the cup's wall. On a height map a marble is the same small
blob wherever it lies and the cup a tall ring: a convolution learns the blob once for the whole table
(translation equivariance), and the spatial softmax returns where it is.
"""
from __future__ import annotations

from typing import ClassVar

import torch
from torch import nn

from encoders._common import FrozenBackbone, require
from encoders.pointcloud import PointCloudEncoder
from encoders.rgb import SpatialSoftmax
from ppsmm.encoder import SensorEncoder
from ppsmm.registry import ENCODERS

# The test bed's workspace (docs/design.md section 2; `tasks.scene.WORKSPACE_LO/HI`), the table top at z = 0; the
# encoder's defaults, so that the core needs no simulator to build it.
TABLE_X, TABLE_Y = (-0.30, 0.30), (-0.25, 0.25)
MAX_HEIGHT = 0.10
"""heights are clipped here: above the cup's rim (8 cm) nothing on the table is taller than the gripper."""
CONV_CHANNELS = (32, 64, 64, 64)
CONV_STRIDES = (1, 2, 1, 1)


@ENCODERS.register("pointcloud-bev")
class HeightMapPointCloudEncoder(FrozenBackbone, SensorEncoder):
    """World-frame points `(B, N, 3)` (XYZ; colour channels, if any, are ignored) -> `(B, out_dim)`.

    Options (`--set proxy.encoder_kwargs.pointcloud.cells=32`):
        cells: height-map cells per side (32: 1.9 x 1.6 cm over the default 60 x 50 cm table, about a marble's
            radius).
        x_range, y_range: the table area mapped (metres, world frame); points outside it are left out.
        max_height: heights are clipped to [0, max_height] metres above z = 0 (the table top).
        keypoints: spatial-softmax keypoints.
        backbone: start the conv backbone from pretrained weights (`suite-bev/front`, made by
            `ppsmm.cloud_pretraining --encoder pointcloud-bev`, or a `.safetensors` file); None: random.
        freeze_backbone: keep the conv backbone fixed; the keypoints and the projection stay trainable.
    """

    input_dtypes: ClassVar[tuple[torch.dtype, ...]] = (torch.float32,)

    def __init__(self, input_shape: tuple[int, ...], out_dim: int = 128, cells: int = 32,
                 x_range: tuple[float, float] = TABLE_X, y_range: tuple[float, float] = TABLE_Y,
                 max_height: float = MAX_HEIGHT, keypoints: int = 32, backbone: str | None = None,
                 freeze_backbone: bool = False):
        super().__init__(input_shape, out_dim)
        name = type(self).__name__
        require(len(self.input_shape) == 2 and self.input_shape[1] in (3, 6), name, "input_shape",
                "(N, 3) XYZ or (N, 6) XYZ+RGB", self.input_shape)
        require(isinstance(cells, int) and not isinstance(cells, bool) and 8 <= cells <= 256, name, "cells",
                "an integer from 8 to 256", cells)
        for option, (lo, hi) in (("x_range", x_range), ("y_range", y_range)):
            require(float(lo) < float(hi), name, option, "(low, high) with low < high", (lo, hi))
        require(float(max_height) > 0, name, "max_height", "> 0 metres", max_height)
        self.cells, self.max_height = int(cells), float(max_height)
        self.register_buffer("lo", torch.tensor([float(x_range[0]), float(y_range[0])]), persistent=False)
        self.register_buffer("size", torch.tensor([float(x_range[1] - x_range[0]), float(y_range[1] - y_range[0])]),
                             persistent=False)
        layers, c_in, side = [], 2, self.cells
        for c_out, stride in zip(CONV_CHANNELS, CONV_STRIDES):
            layers += [nn.Conv2d(c_in, c_out, 3, stride, 1), nn.GroupNorm(8, c_out), nn.ReLU()]
            c_in, side = c_out, (side - 1) // stride + 1
        self.backbone = nn.Sequential(*layers)
        self.attach_backbone(self.backbone, backbone, freeze_backbone)
        self.pool = nn.Sequential(nn.Conv2d(c_in, keypoints, 1), SpatialSoftmax(side, side))
        self.proj = nn.Linear(2 * keypoints, self.out_dim)

    def height_map(self, x: torch.Tensor) -> torch.Tensor:
        """`(B, N, C)` -> `(B, 2, cells, cells)`: the tallest point of each cell over `max_height` (0 where empty) and
        whether the cell holds a point; rows index x, columns y."""
        xyz = x[..., :3].float()
        where = (xyz[..., :2] - self.lo) / self.size  # (B, N, 2) in [0, 1) on the table
        inside = ((where >= 0) & (where < 1)).all(-1)  # (B, N)
        ij = (where.clamp(0, 1 - 1e-6) * self.cells).long()
        flat = ij[..., 0] * self.cells + ij[..., 1]  # (B, N)
        height = xyz[..., 2].clamp(0, self.max_height) / self.max_height * inside
        empty = xyz.new_zeros(xyz.shape[0], self.cells * self.cells)
        tallest = empty.scatter_reduce(1, flat, height, "amax", include_self=True)
        occupied = empty.scatter_reduce(1, flat, inside.float(), "amax", include_self=True)
        return torch.stack([tallest, occupied], 1).view(-1, 2, self.cells, self.cells)

    def feature_shape(self) -> tuple[int, int, int]:
        """Per-sample shape `(C, h, w)` of the backbone's feature map."""
        side = self.cells
        for stride in CONV_STRIDES:
            side = (side - 1) // stride + 1
        return (CONV_CHANNELS[-1], side, side)

    def backbone_features(self, x: torch.Tensor) -> torch.Tensor:
        """`(B, N, C)` points -> the backbone's feature map `(B, 64, cells / 2, cells / 2)` (no gradient if frozen)."""
        self.check_input(x, "pointcloud")
        with torch.no_grad():  # the points are data: nothing upstream of the map is trained
            grid = self.height_map(x)
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.freeze_backbone):
            return self.backbone(grid)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """`(B, N, C)` float32 (or, frozen, the feature map) -> `(B, out_dim)`."""
        features = x.float() if self.is_feature_map(x) else self.backbone_features(x)
        return self.proj(self.pool(features))

    @classmethod
    def example_input_shape(cls) -> tuple[int, ...]:
        return PointCloudEncoder.example_input_shape()

    fake_input = PointCloudEncoder.fake_input  # the same table-top box of random points
