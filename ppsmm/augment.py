"""Student-side augmentation of observations, keyed by modality (paper App. training details; docs/design.md sec. 6).

The authors augment the proxy (the student) in both stages and never the base (the teacher is queried on the clean
observation): RGB ~95% crop, +-5 deg rotation and colour jitter; point clouds 5 mm jitter, 5% dropout and
resampling. For audio we add a common gain, a circular time shift (the ringtone is periodic, so a shifted window is
a window the microphones could have heard) and background noise. Augmentation is a training-time transform only:
evaluation never calls it.

A plugin sensor registers its own:

    from ppsmm.augment import AUGMENTATIONS

    @AUGMENTATIONS.register("my_sensor")          # the modality of the keys it applies to
    def my_augment(x, config, generator):         # (B, *shape) -> (B, *shape), same dtype
        return x + config.scale("my_sensor", 0.01) * torch.randn(x.shape, generator=generator)
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Mapping

import torch
import torch.nn.functional as F

from ppsmm.provenance import KEYED_WHEN_SET
from ppsmm.registry import Registry
from ppsmm.specs import SpecError, modality_of

Augmentation = Callable[[torch.Tensor, "AugmentConfig", torch.Generator], torch.Tensor]
AUGMENTATIONS = Registry("augmentation")


@dataclass(frozen=True)
class AugmentConfig:
    """Attributes (the authors' magnitudes where they give them):
        enabled: False turns every augmentation off.
        rgb_crop: side of the random crop as a fraction of the image (0.95), resized back.
        rgb_rotate_deg: rotation drawn uniformly in +-this many degrees (5).
        rgb_brightness, rgb_contrast, rgb_saturation: colour jitter factors drawn in 1 +- this (0.2).
        pointcloud_jitter: std of the per-point Gaussian jitter in metres (5 mm).
        pointcloud_dropout: fraction of points dropped and replaced by copies of kept points (5%), so N stays fixed.
        audio_gain_db: a gain drawn in +-this many dB, the same for every microphone (keeps the level difference).
        audio_shift: circular time shift drawn in +-this fraction of the window.
        audio_noise: std of added white noise (the task's own background noise is 0.002).
        extra: options of plugin augmentations, `{name: value}` (see `scale`).
        cached_views: for cameras whose frozen-backbone features are cached (`ppsmm.feature_cache`), the number of
            augmented views of every frame whose features are cached as well; each training sample then reads one
            of them, drawn uniformly. 0 (the default): cached cameras train unaugmented, since a cached map cannot
            be augmented. Default 0 because, measured on Phone at 1,000 steps per stage, 8 views cut the task
            proxy's lifts from 47 to 28 of 100 with the same pick rate (`results/proxy-recipe`).
    """

    enabled: bool = True
    rgb_crop: float = 0.95
    rgb_rotate_deg: float = 5.0
    rgb_brightness: float = 0.2
    rgb_contrast: float = 0.2
    rgb_saturation: float = 0.2
    pointcloud_jitter: float = 0.005
    pointcloud_dropout: float = 0.05
    audio_gain_db: float = 3.0
    audio_shift: float = 0.1
    audio_noise: float = 0.001
    extra: Mapping[str, float] = field(default_factory=dict)
    cached_views: int = field(default=0, metadata={KEYED_WHEN_SET: True})

    def __post_init__(self) -> None:
        if type(self.cached_views) is not int or self.cached_views < 0:
            raise SpecError(f"augment.cached_views: expected an integer >= 0, got {self.cached_views!r}")
        ranges = {"rgb_crop": (0.5, 1.0), "pointcloud_dropout": (0.0, 0.9)}
        for name, (lo, hi) in ranges.items():
            value = getattr(self, name)
            if not lo <= value <= hi:
                raise SpecError(f"augment.{name}: expected a number in [{lo}, {hi}], got {value!r}")
        for name in ("rgb_rotate_deg", "rgb_brightness", "rgb_contrast", "rgb_saturation", "pointcloud_jitter",
                     "audio_gain_db", "audio_shift", "audio_noise"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise SpecError(f"augment.{name}: expected a finite number >= 0, got {value!r}")

    def scale(self, name: str, default: float) -> float:
        return float(self.extra.get(name, default))


NO_AUGMENTATION = AugmentConfig(enabled=False)
# The recipe's default (the authors augment the student in both stages). Measured on Phone at 1,000 stage-2 steps
# (seeds 1000-1099): the task proxy alone picks the ringing phone in 85% of its lifts with it, 39% without, because
# without it the 50 demo layouts are memorised through vision (100% right on the demo seeds, deaf to the audio).
DEFAULT_AUGMENTATION = AugmentConfig()


def _uniform(batch: int, half_width: float, g: torch.Generator) -> torch.Tensor:
    """`(B,)` draws in [-half_width, half_width]."""
    return (torch.rand(batch, generator=g) * 2.0 - 1.0) * half_width


@AUGMENTATIONS.register("rgb")
def augment_rgb(x: torch.Tensor, config: AugmentConfig, g: torch.Generator) -> torch.Tensor:
    """uint8 `(B, H, W, 3)`: one affine warp (crop + shift + rotation) and colour jitter, back to uint8."""
    b = x.shape[0]
    image = x.permute(0, 3, 1, 2).float().div(255.0)  # (B, 3, H, W)
    angle = _uniform(b, math.radians(config.rgb_rotate_deg), g)
    s = config.rgb_crop
    shift = torch.stack([_uniform(b, 1.0 - s, g), _uniform(b, 1.0 - s, g)], dim=1)  # crop window inside the image
    cos, sin = torch.cos(angle) * s, torch.sin(angle) * s
    theta = torch.stack([torch.stack([cos, -sin, shift[:, 0]], 1), torch.stack([sin, cos, shift[:, 1]], 1)], 1)
    grid = F.affine_grid(theta, list(image.shape), align_corners=False)
    image = F.grid_sample(image, grid, mode="bilinear", padding_mode="border", align_corners=False)
    image = image * (1.0 + _uniform(b, config.rgb_brightness, g)).view(b, 1, 1, 1)
    mean = image.mean(dim=(1, 2, 3), keepdim=True)
    image = mean + (image - mean) * (1.0 + _uniform(b, config.rgb_contrast, g)).view(b, 1, 1, 1)
    gray = (image * torch.tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)).sum(1, keepdim=True)
    image = gray + (image - gray) * (1.0 + _uniform(b, config.rgb_saturation, g)).view(b, 1, 1, 1)
    return image.clamp(0.0, 1.0).mul(255.0).round().to(torch.uint8).permute(0, 2, 3, 1).contiguous()


@AUGMENTATIONS.register("pointcloud")
def augment_pointcloud(x: torch.Tensor, config: AugmentConfig, g: torch.Generator) -> torch.Tensor:
    """float `(B, N, C)` (XYZ first): drop a fraction of points, refill N by resampling kept ones, jitter XYZ."""
    b, n = x.shape[:2]
    keep = torch.rand(b, n, generator=g) >= config.pointcloud_dropout
    keep[:, 0] |= ~keep.any(dim=1)  # never drop every point of a cloud
    # Each dropped slot takes a uniformly drawn kept point of the same cloud.
    weights = keep.float()
    refill = torch.multinomial(weights, n, replacement=True, generator=g)  # (B, N) indices of kept points
    index = torch.where(keep, torch.arange(n).expand(b, n), refill)
    out = torch.gather(x, 1, index[..., None].expand(-1, -1, x.shape[2])).clone()
    out[..., :3] += config.pointcloud_jitter * torch.randn(out[..., :3].shape, generator=g)
    return out


@AUGMENTATIONS.register("audio")
def augment_audio(x: torch.Tensor, config: AugmentConfig, g: torch.Generator) -> torch.Tensor:
    """float `(B, M, T)`: a common gain, a circular shift in time, white noise."""
    b, _, t = x.shape
    gain = 10.0 ** (_uniform(b, config.audio_gain_db, g) / 20.0)
    shifts = _uniform(b, config.audio_shift * t, g).round().long()
    rolled = torch.stack([torch.roll(x[i], int(shifts[i]), dims=-1) for i in range(b)])
    return rolled * gain.view(b, 1, 1) + config.audio_noise * torch.randn(x.shape, generator=g)


def augment(obs: Mapping[str, torch.Tensor], config: AugmentConfig, generator: torch.Generator
            ) -> dict[str, torch.Tensor]:
    """The batch `{key: (B, *shape)}` with each key's modality augmentation applied (keys whose modality has none,
    e.g. state, pass through). Deterministic for a given generator state; shapes and dtypes are kept."""
    if not config.enabled:
        return dict(obs)
    out = {}
    for key, value in obs.items():
        modality = modality_of(key)
        if modality not in AUGMENTATIONS:
            out[key] = value
            continue
        result = AUGMENTATIONS.get(modality)(value, config, generator)
        if result.shape != value.shape or result.dtype != value.dtype:
            raise SpecError(f"augmentation {modality!r} for {key!r}: expected {tuple(value.shape)} {value.dtype}, "
                            f"got {tuple(result.shape)} {result.dtype}")
        out[key] = result
    return out
