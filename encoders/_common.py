"""Small helpers shared by the built-in encoders: input-shape checks at construction, fake inputs for tests, and
the pretrained (optionally frozen) backbone they may start from."""
from __future__ import annotations

import torch
from torch import nn

from ppsmm.backbones import load_backbone
from ppsmm.specs import SpecError


def require(condition: bool, encoder: str, what: str, expected: str, actual: object) -> None:
    """Raise SpecError `"<encoder>: <what> must be <expected>, got <actual>"` unless `condition` holds."""
    if not condition:
        raise SpecError(f"{encoder}: {what} must be {expected}, got {actual!r}")


def conv_out(size: int, kernel: int, stride: int, padding: int) -> int:
    """Output length of a convolution along one axis (PyTorch's formula, dilation 1)."""
    return (size + 2 * padding - kernel) // stride + 1


def seeded_generator(seed: int) -> torch.Generator:
    """A CPU generator, so fake inputs do not touch (or depend on) the global RNG."""
    return torch.Generator().manual_seed(int(seed))


def load_pretrained(module: nn.Module, spec: str, encoder: str, input_shape: tuple[int, ...]) -> None:
    """Load the backbone `spec` (`ppsmm.backbones`: `NAME/CAMERA` or a `.safetensors` file) into `module`; weights
    that do not fit are a ValueError naming the encoder, the backbone, the input shape and the tensors' shapes."""
    weights = load_backbone(spec)
    try:
        module.load_state_dict(weights)
    except RuntimeError as err:  # e.g. an XYZ backbone given to an XYZ+RGB cloud
        shapes = {k: tuple(v.shape) for k, v in weights.items()}
        raise ValueError(f"{encoder}: backbone {spec!r} does not fit input_shape {input_shape} "
                         f"(its tensors: {shapes})") from err


class FrozenBackbone:
    """The part of an encoder a shipped backbone file holds, optionally frozen; a frozen one takes its backbone's
    features in place of its sensor (`backbone_features`, `feature_shape`), so training can reuse features
    computed once per dataset frame (`ppsmm.feature_cache`). Mixed in before `SensorEncoder`."""

    backbone_source: str | None = None
    freeze_backbone: bool = False

    def attach_backbone(self, module: nn.Module, spec: str | None, freeze: bool) -> None:
        """Record `spec` and `freeze`; start `module` from the backbone `spec` (None: random) and freeze it."""
        self.backbone_source, self.freeze_backbone = spec, bool(freeze)
        if spec is not None:
            load_pretrained(module, spec, type(self).__name__, self.input_shape)
        if self.freeze_backbone:
            module.requires_grad_(False)

    def frozen_modules(self) -> list[nn.Module]:
        """What `freeze_backbone` holds fixed: the backbone (an encoder that ships more with it adds those parts)."""
        return [self.backbone] if self.freeze_backbone else []

    def is_feature_map(self, x: torch.Tensor) -> bool:
        """True when `x` is a cached feature map this frozen encoder takes in place of its sensor."""
        return self.freeze_backbone and x.is_floating_point() and tuple(x.shape[1:]) == tuple(self.feature_shape())
