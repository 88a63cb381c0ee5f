"""Frozen-backbone features computed once per dataset frame and cached beside the dataset.

A proxy whose RGB encoders freeze their backbone (`freeze_backbone=True`) sees the same backbone feature map for a
frame at every step, so training computes it once (`frozen_features`) and feeds the map in place of the image
(`RGBEncoder.is_feature_map`). The cache file's name carries a key over the backbone's weights, the dataset's content
and the camera shape: a cache made by another backbone or for other data is never read, and is replaced.
Student augmentation cannot act on a cached map: cached cameras are trained unaugmented (the other sensors keep
theirs).

Features are computed on the encoder's device and the cache is kept on the CPU (and on disk) whatever that device
is. A cache made on a GPU carries the device type in its name and key: its float16 maps differ from the CPU's by
rounding, so a CPU run never reads one (and keeps giving the same weights for the same seed), and vice versa.
"""
from __future__ import annotations

import copy
import hashlib
import os
import re
from pathlib import Path
from typing import Mapping

import numpy as np
import torch
from torch import nn

from ppsmm.precision import module_device
from ppsmm.provenance import data_fingerprint

CACHE_DIR = "cache"
"""folder in the dataset's root (listed among the entries `write_dataset` owns)."""
CHUNK = 256  # frames per backbone forward while filling a cache: bounds peak memory (~256 x 64 KB activations)


def frozen_encoders(policy: nn.Module) -> dict[str, nn.Module]:
    """`key -> encoder` of a policy's sensor encoders that accept cached feature maps (frozen backbones)."""
    encoders = policy.obs_encoder.encoders
    return {k: e for k, e in encoders.items() if getattr(e, "freeze_backbone", False)}


def weights_fingerprint(backbone: nn.Module) -> str:
    """`encoders.backbones.backbone_fingerprint` of a backbone wherever it lives (it reads the weights as numpy,
    so a GPU backbone is hashed through a CPU copy; the float32 bytes, hence the hash, are the same)."""
    from encoders.backbones import backbone_fingerprint

    if module_device(backbone).type != "cpu":
        backbone = copy.deepcopy(backbone).cpu()
    return backbone_fingerprint(backbone)


def device_tag(encoder: nn.Module) -> str:
    """"" on the CPU (the names and keys caches always had), else the device type ("cuda")."""
    kind = module_device(encoder).type
    return "" if kind == "cpu" else kind


def cache_key(encoder: nn.Module, data_sha: str, key: str) -> str:
    text = f"{key}|{tuple(encoder.input_shape)}|{weights_fingerprint(encoder.backbone)}|{data_sha}"
    tag = device_tag(encoder)
    return hashlib.sha256((text + (f"|{tag}" if tag else "")).encode()).hexdigest()[:16]


def compute_features(encoder: nn.Module, frames: np.ndarray) -> torch.Tensor:
    """`(N, H, W, 3)` uint8 -> `(N, C, h, w)` float16 backbone features on the CPU, computed on the encoder's
    device in float32 and eval mode (as inference)."""
    was_training, device = encoder.training, module_device(encoder)
    encoder.eval()
    try:
        with torch.no_grad():
            parts = [encoder.backbone_features(torch.from_numpy(frames[i:i + CHUNK]).to(device))
                     .to(torch.float16).cpu() for i in range(0, len(frames), CHUNK)]
    finally:
        encoder.train(was_training)
    # Contiguous, as the cache file stores it: the backbone's output may be channels-last, and a run that trains on
    # freshly computed maps must see the same memory layout (hence the same kernels, bit for bit) as one that
    # reads them back from the cache.
    return torch.cat(parts).contiguous()


def _cache_file(root: Path, key: str, digest: str, tag: str = "") -> Path:
    return root / CACHE_DIR / f"rgb-features-{key.replace('/', '-')}-{tag + '-' if tag else ''}{digest}.safetensors"


def _stale_caches(path: Path, key: str, tag: str) -> list[Path]:
    """This camera's other caches made on the same kind of device as `path` (another backbone's or dataset's)."""
    name = re.escape(key.replace('/', '-'))
    pattern = re.compile(rf"rgb-features-{name}-{re.escape(tag) + '-' if tag else ''}[0-9a-f]{{16}}\.safetensors")
    return [p for p in path.parent.iterdir() if pattern.fullmatch(p.name) and p != path]


def _load_or_build(encoder: nn.Module, frames: np.ndarray, root: Path | None, key: str, data_sha: str) -> torch.Tensor:
    from safetensors.torch import load_file, save_file

    digest, tag = cache_key(encoder, data_sha, key), device_tag(encoder)
    if root is None:
        return compute_features(encoder, frames)
    path = _cache_file(root, key, digest, tag)
    if path.is_file():
        cached = load_file(str(path)).get("features")
        if cached is not None and cached.shape[0] == len(frames):
            return cached
    features = compute_features(encoder, frames)
    path.parent.mkdir(parents=True, exist_ok=True)
    for stale in _stale_caches(path, key, tag):
        stale.unlink()  # another backbone's or dataset's cache for this camera: never reused
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    save_file({"features": features.contiguous()}, str(tmp), metadata={"key": key, "digest": digest})
    os.replace(tmp, path)
    return features


def frozen_features(policy: nn.Module, data) -> dict[str, torch.Tensor]:
    """`key -> (N, C, h, w)` float16 features of every dataset frame for each frozen-backbone camera of `policy`
    (read from `data.root/cache/` when a valid cache exists, else computed and written there). Empty when nothing
    is frozen."""
    frozen = frozen_encoders(policy)
    if not frozen:
        return {}
    data_sha = data_fingerprint(data)
    root = getattr(data, "root", None)
    return {k: _load_or_build(e, data.obs[k], None if root is None else Path(root), k, data_sha)
            for k, e in frozen.items()}


def with_features(obs: Mapping[str, torch.Tensor], features: Mapping[str, torch.Tensor], idx: np.ndarray
                  ) -> dict[str, torch.Tensor]:
    """`obs` with each cached camera replaced by its feature maps of frames `idx` (float32)."""
    rows = torch.from_numpy(np.asarray(idx))
    return {**obs, **{k: f[rows].float() for k, f in features.items()}}


def shared_frozen_keys(a: nn.Module, b: nn.Module) -> tuple[str, ...]:
    """Camera keys where policies `a` and `b` both freeze the same backbone weights: at inference the backbone
    runs once for both (the reference and the task proxy of a frozen-backbone PPS run)."""
    fa, fb = frozen_encoders(a), frozen_encoders(b)
    return tuple(k for k in fa if k in fb and tuple(fa[k].input_shape) == tuple(fb[k].input_shape)
                 and weights_fingerprint(fa[k].backbone) == weights_fingerprint(fb[k].backbone))


def share_backbones(policy: nn.Module, obs: Mapping[str, torch.Tensor], keys: tuple[str, ...]
                    ) -> dict[str, torch.Tensor]:
    """`obs` with each camera of `keys` replaced by `policy`'s frozen backbone features of it `(B, C, h, w)`."""
    encoders = policy.obs_encoder.encoders
    return {**obs, **{k: encoders[k].backbone_features(obs[k]) for k in keys}}
