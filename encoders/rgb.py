"""RGB camera encoder: a small GroupNorm conv net over uint8 images `(B, H, W, 3)`."""
from __future__ import annotations

from typing import ClassVar

import torch
from torch import nn

from encoders._common import FrozenBackbone, conv_out, require, seeded_generator
from ppsmm.encoder import SensorEncoder
from ppsmm.registry import ENCODERS

# ImageNet statistics: a fixed, data-independent normalisation, so an encoder behaves the same before and after
# it has seen any data (no running statistics, unlike BatchNorm).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# (out_channels, kernel, stride, padding) per conv layer: 64x64 -> 32 -> 16 -> 8 -> 8 feature map.
CONV_LAYERS = ((32, 5, 2, 2), (64, 3, 2, 1), (128, 3, 2, 1), (128, 3, 1, 1))


def _conv_block(c_in: int, c_out: int, kernel: int, stride: int, padding: int, groups: int) -> nn.Sequential:
    # GroupNorm, not BatchNorm: a sample's features must not depend on the rest of its batch (tested).
    return nn.Sequential(nn.Conv2d(c_in, c_out, kernel, stride, padding), nn.GroupNorm(groups, c_out), nn.ReLU())


class SpatialSoftmax(nn.Module):
    """Feature map `(B, C, h, w)` -> expected 2-D keypoint per channel `(B, 2C)` in [-1, 1].

    Keeps *where* things are, which global average pooling throws away (robomimic / diffusion_policy choice).
    """

    def __init__(self, height: int, width: int):
        super().__init__()
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, height), torch.linspace(-1, 1, width), indexing="ij")
        self.register_buffer("grid", torch.stack([xs.reshape(-1), ys.reshape(-1)], dim=1), persistent=False)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        attention = features.flatten(2).softmax(dim=-1)  # (B, C, h*w)
        return (attention @ self.grid).flatten(1)  # (B, C, 2) -> (B, 2C)


@ENCODERS.register("rgb")
class RGBEncoder(FrozenBackbone, SensorEncoder):
    """Conv net + GroupNorm over uint8 RGB `(B, H, W, 3)` -> `(B, out_dim)` or tokens `(B, T, out_dim)`.

    Args:
        input_shape: `(H, W, 3)`, H and W at least 32 (64-128 px are the supported camera sizes).
        out_dim: feature (or token) width.
        tokens: False -> spatial-softmax keypoints projected to one `(B, out_dim)` feature;
            True -> a `token_grid x token_grid` grid of spatial tokens `(B, token_grid**2, out_dim)` with a learned
            position embedding, for transformer fusion.
        keypoints: number of spatial-softmax keypoints (pooled mode).
        token_grid: side of the token grid (tokens mode); adaptive average pooling makes T independent of H, W.
        backbone: start the conv backbone from pretrained weights: a shipped backbone `NAME/CAMERA` (e.g.
            `suite/front`, see `ppsmm.backbones`) or a `.safetensors` file; None: random initialisation.
        freeze_backbone: keep the backbone fixed (no gradients). A frozen encoder also accepts its backbone's
            feature map `(B, C, h, w)` float in place of the image, so training can reuse features computed once
            per dataset frame (`ppsmm.feature_cache`); the pooling and projection stay trainable.
    """

    input_dtypes: ClassVar[tuple[torch.dtype, ...]] = (torch.uint8,)
    # A permuted NHWC frame is a channels-last view; copying it to plain NCHW first makes the conv + GroupNorm
    # stack faster to train on CPU (`python -m ppsmm.benchmarks.train_step`). The kernels then differ in rounding
    # (up to 1e-3 under bf16), so it applies only in training mode: inference (eval mode), and so every evaluation
    # of the shipped base, stays bit-identical.
    contiguous_nchw: ClassVar[bool] = True
    cpu_speedups: ClassVar[tuple[str, ...]] = ("contiguous_nchw",)

    def __init__(self, input_shape: tuple[int, ...], out_dim: int = 128, tokens: bool = False,
                 keypoints: int = 32, token_grid: int = 4, backbone: str | None = None,
                 freeze_backbone: bool = False):
        super().__init__(input_shape, out_dim)
        name = type(self).__name__
        require(len(self.input_shape) == 3 and self.input_shape[2] == 3, name, "input_shape", "(H, W, 3)",
                self.input_shape)
        require(min(self.input_shape[:2]) >= 32, name, "image size", "at least 32 px", self.input_shape[:2])
        self.tokens, self.token_grid = bool(tokens), int(token_grid)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self.backbone = self._make_backbone()
        self.attach_backbone(self.backbone, backbone, freeze_backbone)
        channels = CONV_LAYERS[-1][0]
        if self.tokens:
            self.pool = nn.AdaptiveAvgPool2d(self.token_grid)
            self.proj = nn.Linear(channels, self.out_dim)
            self.pos_embedding = nn.Parameter(0.02 * torch.randn(self.token_grid ** 2, self.out_dim))
        else:
            h, w = self.feature_size()
            self.pool = nn.Sequential(nn.Conv2d(channels, keypoints, 1), SpatialSoftmax(h, w))
            self.proj = nn.Linear(2 * keypoints, self.out_dim)

    @staticmethod
    def _make_backbone() -> nn.Sequential:
        layers, c_in = [], 3
        for c_out, kernel, stride, padding in CONV_LAYERS:
            layers.append(_conv_block(c_in, c_out, kernel, stride, padding, groups=8))
            c_in = c_out
        return nn.Sequential(*layers)

    def feature_size(self) -> tuple[int, int]:
        """Spatial size `(h, w)` of the backbone's feature map for this encoder's input shape."""
        h, w = self.input_shape[:2]
        for _, kernel, stride, padding in CONV_LAYERS:
            h, w = conv_out(h, kernel, stride, padding), conv_out(w, kernel, stride, padding)
        return h, w

    def output_shape(self, input_shape: tuple[int, ...] | None = None) -> tuple[int, ...]:
        return (self.token_grid ** 2, self.out_dim) if self.tokens else (self.out_dim,)

    def feature_shape(self) -> tuple[int, int, int]:
        """Per-sample shape `(C, h, w)` of the backbone's feature map."""
        return (CONV_LAYERS[-1][0], *self.feature_size())

    def backbone_features(self, x: torch.Tensor) -> torch.Tensor:
        """`(B, H, W, 3)` uint8 -> the backbone's feature map `(B, C, h, w)` (no gradient if frozen)."""
        self.check_input(x, "rgb")
        image = x.permute(0, 3, 1, 2).float().div(255.0)
        if self.contiguous_nchw and self.training:
            image = image.contiguous()
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.freeze_backbone):
            return self.backbone((image - self.mean) / self.std)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """`(B, H, W, 3)` uint8 (or, frozen, the feature map `(B, C, h, w)`) -> `(B, out_dim)` or
        `(B, token_grid**2, out_dim)`."""
        features = x.float() if self.is_feature_map(x) else self.backbone_features(x)  # (B, C, h, w)
        if self.tokens:
            grid = self.pool(features).flatten(2).transpose(1, 2)  # (B, T, C)
            return self.proj(grid) + self.pos_embedding
        return self.proj(self.pool(features))

    @classmethod
    def example_input_shape(cls) -> tuple[int, ...]:
        """The default camera frame (docs/design.md observation conventions)."""
        return (64, 64, 3)

    def fake_input(self, batch: int, seed: int = 0) -> torch.Tensor:
        """A valid random batch `(B, H, W, 3)` uint8, for tests and benchmarks."""
        return torch.randint(0, 256, (batch, *self.input_shape), dtype=torch.uint8, generator=seeded_generator(seed))
