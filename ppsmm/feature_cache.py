"""Frozen-backbone features computed once per dataset frame and cached beside the dataset.

A proxy whose RGB encoders freeze their backbone (`freeze_backbone=True`) sees the same backbone feature map for a
frame at every step, so training computes it once (`frozen_features`) and feeds the map in place of the image
(`RGBEncoder.is_feature_map`). The cache file's name carries a key over the backbone's weights, the dataset's content
and the camera shape: a cache made by another backbone or for other data is never read, and is replaced.
Student augmentation cannot act on a cached map: by default cached cameras are trained unaugmented (the other
sensors keep theirs). With `AugmentConfig.cached_views = V` the features of V augmented views of every frame are
cached as well (`(V, N, C, h, w)`, the views drawn with fixed seeds, so every run on the same data reads the same
ones) and each training sample reads one view drawn uniformly: a frozen backbone then trains on augmented images
too, from a fixed pool of V per frame instead of a fresh draw per step.

Features are computed on the encoder's device and the cache is kept on the CPU (and on disk) whatever that device
is. A cache made on a GPU carries the device type in its name and key: its float16 maps differ from the CPU's by
rounding, so a CPU run never reads one (and keeps giving the same weights for the same seed), and vice versa.
"""
from __future__ import annotations

import copy
import hashlib
import json
import os
import re
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np
import torch
from torch import nn

from ppsmm.augment import NO_AUGMENTATION, AugmentConfig, augment
from ppsmm.backbones import backbone_fingerprint
from ppsmm.checkpoint import cache_root
from ppsmm.precision import module_device
from ppsmm.provenance import config_key, data_fingerprint

CACHE_DIR = "cache"
"""folder in the dataset's root (listed among the entries `write_dataset` owns)."""
CHUNK = 256  # frames per backbone forward while filling a cache: bounds peak memory (~256 x 64 KB activations)
VIEW_SEED = 104_729  # seeds view v's augmentation draws (VIEW_SEED + v): the same views on every run


@dataclass(frozen=True)
class AugmentedViews:
    """The cached backbone features of V augmented views of every frame, `features (V, N, *map_shape)`; a type of its
    own, so that no feature shape (a conv map or a ViT's tokens) can be mistaken for a view axis."""

    features: torch.Tensor


def frozen_encoders(policy: nn.Module) -> dict[str, nn.Module]:
    """`key -> encoder` of a policy's sensor encoders that accept cached feature maps (frozen backbones)."""
    encoders = policy.obs_encoder.encoders
    return {k: e for k, e in encoders.items() if getattr(e, "freeze_backbone", False)}


def frozen_parameters(policy: nn.Module) -> list[nn.Parameter]:
    """Every parameter a frozen encoder holds fixed: its backbone and what ships with it (`frozen_modules`, e.g.
    the object tokens' detector; an encoder without it: its `backbone`)."""
    out = []
    for e in frozen_encoders(policy).values():
        modules = e.frozen_modules() if hasattr(e, "frozen_modules") else [e.backbone]
        out += [p for m in modules for p in m.parameters()]
    return out


def frozen_backbone_ids(policy: nn.Module) -> set[int]:
    """`id()` of every parameter the frozen encoders hold fixed: they never get a gradient (their features are
    cached), whatever their `requires_grad` says."""
    return {id(p) for p in frozen_parameters(policy)}


def weights_fingerprint(backbone: nn.Module) -> str:
    """`ppsmm.backbones.backbone_fingerprint` of a backbone wherever it lives (it reads the weights as numpy,
    so a GPU backbone is hashed through a CPU copy; the float32 bytes, hence the hash, are the same)."""
    if module_device(backbone).type != "cpu":
        backbone = copy.deepcopy(backbone).cpu()
    return backbone_fingerprint(backbone)


def device_tag(encoder: nn.Module) -> str:
    """"" on the CPU (the names and keys caches always had), else the device type ("cuda")."""
    kind = module_device(encoder).type
    return "" if kind == "cpu" else kind


def cache_key(encoder: nn.Module, data_sha: str, key: str, views: str = "") -> str:
    """`views`: "" for the clean frames' cache, else what the augmented views depend on (`_views_part`)."""
    text = f"{key}|{tuple(encoder.input_shape)}|{weights_fingerprint(encoder.backbone)}|{data_sha}"
    text += f"|{views}" if views else ""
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


def compute_view_features(encoder: nn.Module, frames: np.ndarray, key: str, augmentation: AugmentConfig,
                          views: int) -> torch.Tensor:
    """`(N, H, W, 3)` uint8 -> `(views, N, C, h, w)` float16: the backbone features of `views` augmented copies of
    every frame (view v drawn by `augment` from a generator seeded `VIEW_SEED + v`)."""
    out = []
    for v in range(views):
        g = torch.Generator().manual_seed(VIEW_SEED + v)
        seen = [augment({key: torch.from_numpy(frames[i:i + CHUNK])}, augmentation, g)[key].numpy()
                for i in range(0, len(frames), CHUNK)]
        out.append(compute_features(encoder, np.concatenate(seen)))
    return torch.stack(out)


def _views_part(augmentation: AugmentConfig, views: int) -> str:
    return "" if not views else json.dumps({"views": views, "seed": VIEW_SEED, "augment": config_key(augmentation)},
                                           sort_keys=True)


def _cache_file(root: Path, key: str, digest: str, tag: str = "") -> Path:
    return root / CACHE_DIR / f"rgb-features-{key.replace('/', '-')}-{tag + '-' if tag else ''}{digest}.safetensors"


def _stale_caches(path: Path, key: str, tag: str) -> list[Path]:
    """This camera's other caches made on the same kind of device as `path` (another backbone's or dataset's)."""
    name = re.escape(key.replace('/', '-'))
    pattern = re.compile(rf"rgb-features-{name}-{re.escape(tag) + '-' if tag else ''}[0-9a-f]{{16}}\.safetensors")
    return [p for p in path.parent.iterdir() if pattern.fullmatch(p.name) and p != path]


def _load_or_build(encoder: nn.Module, frames: np.ndarray, root: Path | None, key: str, data_sha: str,
                   augmentation: AugmentConfig = NO_AUGMENTATION, views: int = 0) -> torch.Tensor:
    def build() -> torch.Tensor:
        if views:
            return compute_view_features(encoder, frames, key, augmentation, views)
        return compute_features(encoder, frames)

    digest = cache_key(encoder, data_sha, key, _views_part(augmentation, views))
    tag = "-".join(t for t in (device_tag(encoder), f"v{views}" if views else "") if t)
    if root is None:
        return build()
    expected = (views, len(frames)) if views else (len(frames),)
    for folder in (root, fallback_root(data_sha)):
        cached = _read_verified(_cache_file(folder, key, digest, tag), expected)
        if cached is not None:
            return cached
    features = build().contiguous()
    folders = (root, fallback_root(data_sha)) if _writable(root) else (fallback_root(data_sha),)
    for i, folder in enumerate(folders):
        try:
            _write(_cache_file(folder, key, digest, tag), features, key, digest, tag)
            return features
        except OSError:  # a read-only dataset (a read-only mount, say): the user's cache folder instead
            if i + 1 == len(folders):
                raise
    return features


def _write(path: Path, features: torch.Tensor, key: str, digest: str, tag: str) -> None:
    """Write a cache atomically with the checksum of its bytes, removing this camera's stale caches there."""
    from safetensors.torch import save_file

    path.parent.mkdir(parents=True, exist_ok=True)
    for stale in _stale_caches(path, key, tag):
        stale.unlink()  # another backbone's or dataset's cache for this camera: never reused
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    save_file({"features": features}, str(tmp), metadata={"key": key, "digest": digest,
                                                         "sha256": tensor_sha256(features)})
    os.replace(tmp, path)


def tensor_sha256(tensor: torch.Tensor) -> str:
    """sha256 of a tensor's bytes (its dtype and shape are the file's own)."""
    return hashlib.sha256(tensor.contiguous().view(torch.uint8).numpy().tobytes()).hexdigest()


def _read_verified(path: Path, expected: tuple[int, ...]) -> torch.Tensor | None:
    """The features of the cache at `path` if it holds `expected` leading dims and its bytes are those it was
    saved with (`sha256` in its metadata); None if it is absent. A truncated, corrupted or unchecked cache (made
    before caches carried a checksum) is reported and None returned, so it is built again under the same key:
    training never reads features other than the backbone's."""
    from safetensors import safe_open

    if not path.is_file():
        return None
    try:
        with safe_open(str(path), framework="pt") as f:
            recorded, cached = (f.metadata() or {}).get("sha256"), f.get_tensor("features")
    except Exception as err:  # safetensors raises its own error type for a truncated or damaged file
        problem = f"unreadable ({type(err).__name__})"
    else:
        if tuple(cached.shape[:len(expected)]) != expected:
            problem = f"of another shape ({tuple(cached.shape)})"
        elif recorded is None:
            problem = "without a checksum (made by an earlier ppsmm)"
        elif tensor_sha256(cached) != recorded:
            problem = "corrupted (its checksum does not match)"
        else:
            return cached
    warnings.warn(f"feature cache {path} is {problem}; building it again", stacklevel=3)
    return None


def fallback_root(data_sha: str) -> Path:
    """Where the caches of a dataset whose folder cannot be written (read-only) go: `$PPSMM_CACHE_DIR` or
    `~/.cache/ppsmm`, in a folder of the data's fingerprint."""
    return cache_root() / "datasets" / data_sha[:16]


def _writable(root: Path) -> bool:
    folder = root / CACHE_DIR
    return os.access(folder if folder.is_dir() else root, os.W_OK)


def frozen_features(policy: nn.Module, data, augmentation: AugmentConfig = NO_AUGMENTATION
                    ) -> dict[str, torch.Tensor | AugmentedViews]:
    """`key -> (N, C, h, w)` float16 features of every dataset frame for each frozen-backbone camera of `policy`
    (read from `data.root/cache/` when a valid cache exists, else computed and written there); with
    `augmentation.cached_views = V > 0` (and augmentation enabled) `AugmentedViews` of `(V, N, C, h, w)`, the
    features of V augmented views of every frame instead. Empty when nothing is frozen."""
    frozen = frozen_encoders(policy)
    if not frozen:
        return {}
    views = augmentation.cached_views if augmentation.enabled else 0
    data_sha = data_fingerprint(data)
    root = getattr(data, "root", None)
    out: dict[str, torch.Tensor | AugmentedViews] = {}
    for k, e in frozen.items():
        maps = _load_or_build(e, data.obs[k], None if root is None else Path(root), k, data_sha, augmentation, views)
        out[k] = AugmentedViews(maps) if views else maps
    return out


def with_features(obs: Mapping[str, torch.Tensor], features: Mapping[str, torch.Tensor | AugmentedViews],
                  idx: np.ndarray, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
    """`obs` with each cached camera replaced by its feature maps of frames `idx` (float32): rows of an
    `(N, C, h, w)` cache, or of `AugmentedViews`, one view per sample drawn from `generator` (required then)."""
    rows = torch.from_numpy(np.asarray(idx))
    out = dict(obs)
    for k, f in features.items():
        if isinstance(f, AugmentedViews):
            views = f.features.shape[0]
            if generator is None:
                raise ValueError(f"with_features: {k!r} holds {views} augmented views per frame; expected a "
                                 "generator to draw one per sample, got None")
            out[k] = f.features[torch.randint(0, views, (len(rows),), generator=generator), rows].float()
        else:
            out[k] = f[rows].float()
    return out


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
