"""Point-cloud encoder with local grouping: one token per region of the cloud (PointNet++ set abstraction).

Why: on Marble the DP3 PointNet (`encoders.pointcloud`: one max-pool over all points) gives one feature from which
no readout finds the marbles — 7-9 cm off on validation layouts, where a fixed geometric readout of the same cloud
is 0.7 cm off (results/marble-probe). A global max keeps, per channel, one point's response and loses which of
several objects produced it. Here the cloud is cut into `groups` regions around farthest-point centroids, each
region is described by a small PointNet over its points' offsets from its centroid (its shape), and each token also
carries where its centroid is: a marble becomes a token with a marble's shape at the marble's place, which the
action expert's attention can pick out (Qi et al., "PointNet++", 2017; DP3's paper notes that local grouping is
what a global PointNet lacks).
"""
from __future__ import annotations

from typing import ClassVar

import torch
from torch import nn

from encoders._common import require
from encoders.pointcloud import PointCloudEncoder
from ppsmm.encoder import SensorEncoder
from ppsmm.registry import ENCODERS

LOCAL_WIDTHS = (64, 128)
"""widths of the shared per-point MLP inside a group (half of DP3's three layers: a group holds few points)."""


def farthest_point_indices(points: torch.Tensor, count: int) -> torch.Tensor:
    """`(B, N, 3)` -> `(B, count)` indices of farthest-point-sampled centroids.

    The first centroid is the point farthest from the cloud's mean, not point 0, so the choice does not depend on the
    order of the points (up to exact ties of distances)."""
    with torch.no_grad():
        xyz = points.float()
        batch = torch.arange(xyz.shape[0], device=xyz.device)
        nearest = ((xyz - xyz.mean(1, keepdim=True)) ** 2).sum(-1)  # (B, N): distance to the mean, first round only
        chosen = torch.empty(xyz.shape[0], count, dtype=torch.long, device=xyz.device)
        for i in range(count):
            chosen[:, i] = last = nearest.argmax(-1)
            gap = ((xyz - xyz[batch, last][:, None]) ** 2).sum(-1)
            nearest = gap if i == 0 else torch.minimum(nearest, gap)
        return chosen


def gather_points(points: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """`(B, N, C)` and `(B, ...)` indices -> `(B, ..., C)`."""
    flat = index.reshape(index.shape[0], -1)
    picked = torch.gather(points, 1, flat[..., None].expand(-1, -1, points.shape[-1]))
    return picked.reshape(*index.shape, points.shape[-1])


def _mlp(widths: tuple[int, ...], in_channels: int) -> list[nn.Module]:
    layers: list[nn.Module] = []
    for width in widths:
        layers += [nn.Linear(in_channels, width), nn.LayerNorm(width), nn.ReLU(inplace=True)]
        in_channels = width
    return layers


@ENCODERS.register("pointcloud-groups")
class GroupedPointCloudEncoder(SensorEncoder):
    """World-frame points `(B, N, 3)` XYZ or `(B, N, 6)` XYZ+RGB -> `groups` tokens `(B, groups, out_dim)`.

    Each token: the max over a shared MLP of the `group_size` nearest points' offsets from a farthest-point centroid
    (divided by `scale` metres, so a marble's offsets are of order one), concatenated with the centroid's world
    position, then projected. Options (`--set proxy.encoder_kwargs.pointcloud.groups=16`):
        groups: centroids, one token each.
        group_size: points per group (nearest to its centroid).
        scale: metres that map to one unit of the offsets.
    """

    input_dtypes: ClassVar[tuple[torch.dtype, ...]] = (torch.float32,)

    def __init__(self, input_shape: tuple[int, ...], out_dim: int = 128, groups: int = 16, group_size: int = 16,
                 scale: float = 0.02):
        super().__init__(input_shape, out_dim)
        name = type(self).__name__
        require(len(self.input_shape) == 2 and self.input_shape[1] in (3, 6), name, "input_shape",
                "(N, 3) XYZ or (N, 6) XYZ+RGB", self.input_shape)
        points = self.input_shape[0]
        for option, value in (("groups", groups), ("group_size", group_size)):
            require(isinstance(value, int) and not isinstance(value, bool) and 1 <= value <= points, name, option,
                    f"an integer from 1 to the cloud's {points} points", value)
        require(isinstance(scale, (int, float)) and not isinstance(scale, bool) and scale > 0, name, "scale",
                "a length in metres > 0", scale)
        self.groups, self.group_size, self.scale = int(groups), int(group_size), float(scale)
        channels = self.input_shape[1]
        self.local = nn.Sequential(*_mlp(LOCAL_WIDTHS, channels))
        # The token: the group's shape and where it is (3 world coordinates, plus colour when the cloud has it).
        self.proj = nn.Sequential(nn.Linear(LOCAL_WIDTHS[-1] + channels, self.out_dim), nn.ReLU(),
                                  nn.Linear(self.out_dim, self.out_dim), nn.LayerNorm(self.out_dim))

    def output_shape(self, input_shape: tuple[int, ...] | None = None) -> tuple[int, ...]:
        return (self.groups, self.out_dim)

    def group(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """`(B, N, C)` -> centroids `(B, G, C)` and each group's points `(B, G, K, C)` (K nearest, centroid included)."""
        centroids = gather_points(x, farthest_point_indices(x[..., :3], self.groups))
        with torch.no_grad():
            gaps = torch.cdist(centroids[..., :3].float(), x[..., :3].float())  # (B, G, N)
            nearest = gaps.topk(self.group_size, dim=-1, largest=False).indices  # (B, G, K)
        return centroids, gather_points(x, nearest)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """`(B, N, C)` float32 -> `(B, groups, out_dim)`."""
        self.check_input(x, "pointcloud")
        centroids, members = self.group(x)
        offsets = members[..., :3] - centroids[..., None, :3]
        local = torch.cat([offsets / self.scale, members[..., 3:]], dim=-1)  # colour (if any) kept as it is
        shape = self.local(local).max(dim=2).values  # (B, G, 128)
        return self.proj(torch.cat([shape, centroids], dim=-1))

    @classmethod
    def example_input_shape(cls) -> tuple[int, ...]:
        return PointCloudEncoder.example_input_shape()

    fake_input = PointCloudEncoder.fake_input  # the same table-top box of random points
