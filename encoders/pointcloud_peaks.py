"""Point-cloud encoder whose tokens are the objects it detects: the height-map conv net (`encoders.pointcloud_bev`),
a detector map over its cells, and one token per detected peak (plus one for the cup).

Why: with the height-map backbone pretrained on suite layouts (`suite-bev`), its own detector head finds 94% of
Marble's camouflaged marbles within a radius on the validation layouts, fitted on no Marble frame at all
(results/cloud-backbone); yet a proxy built on the same frozen backbone with spatial-softmax pooling places no more
marbles than before, and its token reads the marbles 7 cm off. A spatial softmax returns one expected position per
channel: two identical marbles average to the point between them, and the expert cannot tell them apart. Here each
of the `peaks` strongest local maxima of the marble map becomes its own token (its features, its refined table
position, its score), so the expert's attention can pick the marble it goes for, as object-centric policies do.
"""
from __future__ import annotations

import torch
from torch import nn

from encoders.pointcloud_bev import CONV_CHANNELS, HeightMapPointCloudEncoder
from encoders._common import load_pretrained, require
from ppsmm.registry import ENCODERS

DETECTOR_SUFFIX = "-detector"
"""a backbone file's detector is stored as camera `CAMERA-detector` beside the backbone's `CAMERA`."""


def find_peaks(prob: torch.Tensor, centres: torch.Tensor, count: int) -> tuple[torch.Tensor, ...]:
    """A probability map `(B, 1, s, s)` over cells whose table xy are `centres` `(s*s, 2)` (rows x, columns y) ->
    the `count` strongest local maxima (3 x 3 non-maximum suppression), strongest first: their cells `(B, K)`, their
    positions refined to the probability-weighted mean of their 3 x 3 window `(B, K, 2)`, and their scores `(B, K)`."""
    side = prob.shape[-1]
    is_peak = prob == nn.functional.max_pool2d(prob, 3, 1, 1)
    cells = torch.where(is_peak, prob, torch.zeros_like(prob)).flatten(1).topk(count, dim=1).indices
    windows = nn.functional.unfold(prob, 3, padding=1)  # (B, 9, s*s): each cell's 3 x 3 neighbourhood
    neighbours = nn.functional.unfold(centres.T.reshape(1, 2, side, side), 3, padding=1)  # (1, 18, s*s)
    w = windows.gather(2, cells[:, None].expand(-1, 9, -1)).transpose(1, 2)  # (B, K, 9)
    xy = neighbours.view(1, 2, 9, -1).expand(len(cells), -1, -1, -1)
    xy = xy.gather(3, cells[:, None, None].expand(-1, 2, 9, -1)).permute(0, 3, 2, 1)  # (B, K, 9, 2)
    # padding cells have probability 0 and (0, 0) centres: they weigh nothing
    refined = (w[..., None] * xy).sum(2) / w.sum(2, keepdim=True).clamp(min=1e-6)
    return cells, refined, prob.flatten(1).gather(1, cells)


@ENCODERS.register("pointcloud-peaks")
class PeakTokenPointCloudEncoder(HeightMapPointCloudEncoder):
    """World-frame points `(B, N, 3)` -> `peaks + 1` tokens `(B, peaks + 1, out_dim)`: the marble map's strongest
    local maxima (3 x 3 non-maximum suppression), strongest first, then the cup (the soft arg-max of its map).

    Options as `pointcloud-bev` (but `keypoints`), and:
        peaks: object tokens (Marble holds 1-3 marbles).
        backbone: as `pointcloud-bev`; a shipped backbone's detector (`NAME/CAMERA-detector`, written by
            `ppsmm.cloud_pretraining`) initialises this encoder's, and is frozen with the backbone.
    """

    def __init__(self, input_shape: tuple[int, ...], out_dim: int = 128, peaks: int = 4, **options):
        require(isinstance(peaks, int) and not isinstance(peaks, bool) and peaks >= 1, type(self).__name__, "peaks",
                "an integer >= 1", peaks)
        super().__init__(input_shape, out_dim, **options)
        del self.pool, self.proj  # the keypoint pooling of the parent: replaced by the detections
        self.peaks = int(peaks)
        side = self.feature_shape()[1]
        require(side * side >= self.peaks, type(self).__name__, "peaks", f"at most the {side * side} cells", peaks)
        channels = CONV_CHANNELS[-1]
        self.detector = nn.Conv2d(channels, 2, 1)  # marble logits, cup logits per cell
        source = options.get("backbone")
        if source is not None and not str(source).endswith(".safetensors"):
            load_pretrained(self.detector, str(source) + DETECTOR_SUFFIX, type(self).__name__, self.input_shape)
            if self.freeze_backbone:
                self.detector.requires_grad_(False)
        self.register_buffer("centres", self._cell_centres(side), persistent=False)
        # token input: the cell's features, its table position (x, y over the table's half extent), its score
        self.proj = nn.Sequential(nn.Linear(channels + 3, self.out_dim), nn.ReLU(),
                                  nn.Linear(self.out_dim, self.out_dim), nn.LayerNorm(self.out_dim))
        self.kind_embedding = nn.Parameter(0.02 * torch.randn(2, self.out_dim))  # object token, cup token

    def frozen_modules(self) -> list[nn.Module]:
        """The backbone and, frozen with it, the shipped detector."""
        return super().frozen_modules() + ([self.detector] if self.freeze_backbone else [])

    def _cell_centres(self, side: int) -> torch.Tensor:
        """`(side * side, 2)` table xy of the feature map's cells, rows x and columns y."""
        steps = (torch.arange(side) + 0.5) / side
        xs, ys = self.lo[0] + steps * self.size[0], self.lo[1] + steps * self.size[1]
        gx, gy = torch.meshgrid(xs, ys, indexing="ij")
        return torch.stack([gx.reshape(-1), gy.reshape(-1)], dim=1)

    def output_shape(self, input_shape: tuple[int, ...] | None = None) -> tuple[int, ...]:
        return (self.peaks + 1, self.out_dim)

    def detections(self, features: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Feature map `(B, C, s, s)` -> peak cells `(B, K)`, their refined xy `(B, K, 2)` and scores `(B, K)`, the
        cup map's softmax over the cells `(B, s*s)` and the cup's xy `(B, 2)`."""
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.freeze_backbone):
            maps = self.detector(features)  # (B, 2, s, s)
        cells, refined, score = find_peaks(maps[:, :1].sigmoid(), self.centres, self.peaks)
        cup_weights = maps[:, 1].flatten(1).softmax(-1)
        return cells, refined, score, cup_weights, cup_weights @ self.centres

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """`(B, N, C)` float32 (or, frozen, the cached feature map) -> `(B, peaks + 1, out_dim)`."""
        features = x.float() if self.is_feature_map(x) else self.backbone_features(x)
        cells, refined, score, cup_weights, cup = self.detections(features)
        flat = features.flatten(2)  # (B, C, s*s)
        at = flat.gather(2, cells[:, None].expand(-1, flat.shape[1], -1)).transpose(1, 2)  # (B, K, C)
        cup_features = (flat * cup_weights[:, None]).sum(-1)  # (B, C)
        scale = self.size / 2
        objects = torch.cat([at, refined / scale, score[..., None]], dim=-1)
        cup_token = torch.cat([cup_features, cup / scale, torch.ones_like(cup[:, :1])], dim=-1)[:, None]
        tokens = self.proj(torch.cat([objects, cup_token], dim=1))
        kinds = torch.cat([self.kind_embedding[:1].expand(self.peaks, -1), self.kind_embedding[1:]], dim=0)
        return tokens + kinds
