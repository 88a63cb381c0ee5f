"""Observation validation and fusion: one conditioning-token sequence `(B, T, D)` from a dict of sensor streams.

Core module (torch / numpy only). Encoders are looked up by name in `ppsmm.registry.ENCODERS`; the built-in ones
register when the registry's first lookup imports the `encoders` package, user ones through `--plugin`.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from ppsmm.registry import ENCODERS
from ppsmm.specs import SensorSpec, SpecError, modality_of

# Modality -> encoder name used when a config names no encoder (docs/design.md section 3).
DEFAULT_ENCODERS: dict[str, str] = {"rgb": "rgb", "pointcloud": "pointcloud", "audio": "audio", "state": "state"}

ArrayLike = np.ndarray | torch.Tensor


def _dtype_name(value: ArrayLike) -> str:
    """`"float32"` for both `np.float32` arrays and `torch.float32` tensors."""
    return str(value.dtype).removeprefix("torch.")


def _shape_text(shape: Sequence[int], batched: bool) -> str:
    dims = (["B"] if batched else []) + [str(int(s)) for s in shape]
    return "(" + ", ".join(dims) + ("," if len(dims) == 1 else "") + ")"


def _count_non_finite(value: ArrayLike) -> int:
    if isinstance(value, torch.Tensor):
        return int((~torch.isfinite(value)).sum()) if value.is_floating_point() or value.is_complex() else 0
    return int((~np.isfinite(value)).sum()) if np.issubdtype(value.dtype, np.inexact) else 0


def validate_one(key: str, value: Any, spec: SensorSpec, batched: bool) -> None:
    """Check one stream against its spec: array type, shape, dtype, finiteness. Raises SpecError naming `key`."""
    if not isinstance(value, (np.ndarray, torch.Tensor)):
        raise SpecError(f"obs[{key!r}]: expected a numpy array or torch tensor, got {type(value).__name__}")
    shape = tuple(value.shape)
    expected = (shape[:1] if batched else ()) + spec.shape
    if len(shape) != len(spec.shape) + int(batched) or shape != expected:
        raise SpecError(f"obs[{key!r}]: expected shape {_shape_text(spec.shape, batched)}, got {shape}")
    if _dtype_name(value) != np.dtype(spec.dtype).name:
        raise SpecError(f"obs[{key!r}]: expected dtype {np.dtype(spec.dtype).name}, got {_dtype_name(value)}")
    bad = _count_non_finite(value)
    if bad:
        raise SpecError(f"obs[{key!r}]: expected finite values, got {bad} NaN/Inf of {int(np.prod(shape))}")


def validate_observation(obs: Mapping[str, ArrayLike], specs: Mapping[str, SensorSpec], batched: bool) -> None:
    """Check every stream in `specs` is present in `obs` with the declared shape and dtype, and finite.

    `batched=True` expects a leading batch axis `(B, *spec.shape)`, the same B for every key. Keys of `obs` not in
    `specs` are ignored. Raises SpecError naming the key, the expected and the actual value.
    """
    batch: tuple[str, int] | None = None
    for key, spec in specs.items():
        if key not in obs:
            raise SpecError(f"obs is missing {key!r}: expected {spec.modality} {_shape_text(spec.shape, batched)} "
                            f"{spec.dtype}; got keys {sorted(obs)}")
        validate_one(key, obs[key], spec, batched)
        if batched:
            size = int(obs[key].shape[0])
            if batch is not None and size != batch[1]:
                raise SpecError(f"obs[{key!r}]: expected batch size {batch[1]} (as {batch[0]!r}), got {size}")
            batch = batch or (key, size)


def to_tensors(obs: Mapping[str, Any], device: torch.device | str = "cpu",
               keys: Sequence[str] | None = None) -> dict[str, Any]:
    """numpy arrays -> torch tensors on `device` (dtype kept); tensors are moved; other values pass through.

    `keys` limits the result to those keys (default: all of `obs`); a key missing from `obs` raises SpecError.
    """
    out: dict[str, Any] = {}
    for key in keys if keys is not None else obs:
        if key not in obs:
            raise SpecError(f"obs is missing {key!r}; got keys {sorted(obs)}")
        value = obs[key]
        if isinstance(value, np.ndarray):
            value = torch.from_numpy(np.ascontiguousarray(value))
        out[key] = value.to(device) if isinstance(value, torch.Tensor) else value
    return out


def resolve_encoder_name(key: str, encoders: Mapping[str, str]) -> str | None:
    """The encoder for `key`: a key-specific entry (`"pointcloud/front"`) wins over the modality default."""
    return encoders.get(key, encoders.get(modality_of(key)))


def resolve_encoder_kwargs(key: str, encoder_kwargs: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """Options for `key`'s encoder: the modality's options, overridden by key-specific ones."""
    return {**encoder_kwargs.get(modality_of(key), {}), **encoder_kwargs.get(key, {})}


def _select_keys(specs: Mapping[str, SensorSpec], encoders: Mapping[str, str], keys: Sequence[str] | None) -> list[str]:
    if keys is None:
        chosen = [k for k in sorted(specs) if resolve_encoder_name(k, encoders) is not None]
        if not chosen:
            raise SpecError(f"no sensor in specs {sorted(specs)} has an encoder in the mapping {dict(encoders)}")
        return chosen
    for key in keys:
        if key not in specs:
            raise SpecError(f"keys: {key!r} is not a sensor of the task; expected one of {sorted(specs)}")
        if resolve_encoder_name(key, encoders) is None:
            raise SpecError(f"keys: no encoder for {key!r}; expected an entry {key!r} or {modality_of(key)!r} "
                            f"in the encoder mapping, got {dict(encoders)}")
    if len(set(keys)) != len(keys) or not keys:
        raise SpecError(f"keys: expected a non-empty list of distinct sensor keys, got {list(keys)}")
    return list(keys)


class ObservationEncoder(nn.Module):
    """Encodes a batched observation dict into conditioning tokens `(B, T, token_dim)`.

    Each selected sensor key gets its own encoder (looked up in ENCODERS); its output, one feature `(B, D)` or
    tokens `(B, t, D)`, is projected to `token_dim` (identity when D == token_dim) and tagged with a learned
    per-key embedding so a downstream transformer can tell the sensors apart. Tokens are concatenated in key order.

    Args:
        specs: the task's sensor specs, `key -> SensorSpec`.
        encoders: modality or key -> encoder name; a key-specific entry wins over its modality's. Used as given
            (not merged with DEFAULT_ENCODERS, which is the value when None): `{**DEFAULT_ENCODERS, "rgb/wrist": "x"}`
            overrides one key.
        keys: spec keys to encode, in token order; None -> every spec key (sorted) whose modality or key is mapped.
        token_dim: width D of the output tokens.
        encoder_kwargs: modality or key -> constructor options of that encoder (key-specific options override the
            modality's); `out_dim` defaults to `token_dim`.
        validate: check every observation against the specs in `forward` (shape, dtype, NaN/Inf).
    """

    def __init__(self, specs: Mapping[str, SensorSpec], encoders: Mapping[str, str] | None = None,
                 keys: Sequence[str] | None = None, token_dim: int = 128,
                 encoder_kwargs: Mapping[str, Mapping[str, Any]] | None = None, validate: bool = True):
        super().__init__()
        mapping = dict(DEFAULT_ENCODERS if encoders is None else encoders)
        self.keys = _select_keys(specs, mapping, keys)
        self.specs = {k: specs[k] for k in self.keys}
        self.encoder_names = {k: resolve_encoder_name(k, mapping) for k in self.keys}
        self.token_dim, self.validate = int(token_dim), bool(validate)
        self.encoders, self.projections = nn.ModuleDict(), nn.ModuleDict()
        self.token_layout: dict[str, tuple[int, int]] = {}  # key -> (first token, number of tokens)
        for key in self.keys:
            self._add_encoder(key, resolve_encoder_kwargs(key, encoder_kwargs or {}))
        self.key_embedding = nn.Parameter(0.02 * torch.randn(len(self.keys), self.token_dim))

    def _add_encoder(self, key: str, kwargs: dict[str, Any]) -> None:
        if "." in key:
            raise SpecError(f"sensor key {key!r}: expected no '.' (it names a submodule), got one")
        name = self.encoder_names[key]
        try:
            encoder = ENCODERS.get(name)(self.specs[key].shape, **{"out_dim": self.token_dim, **kwargs})
        except (TypeError, ValueError) as err:  # an option it does not take, or a value it refuses (a backbone
            # made for another encoder): named with the key, not a traceback from its __init__
            raise SpecError(f"encoder {name!r} for {key!r}: {err} (options given: {sorted(kwargs)}; set them with "
                            f"--set proxy.encoder_kwargs.<modality or key>.<option>=..., or clear a key's with "
                            f"--set proxy.encoder_kwargs.{key}={{}})") from err
        out_shape = tuple(encoder.output_shape(self.specs[key].shape))
        if len(out_shape) not in (1, 2):
            raise SpecError(f"encoder {name!r} for {key!r}: expected output shape (D,) or (T, D), got {out_shape}")
        width, count = out_shape[-1], (1 if len(out_shape) == 1 else out_shape[0])
        self.encoders[key] = encoder
        self.projections[key] = nn.Identity() if width == self.token_dim else nn.Linear(width, self.token_dim)
        self.token_layout[key] = (self.token_count, count)

    @property
    def token_count(self) -> int:
        """Number of conditioning tokens T (computed from the encoders' `output_shape`, without data)."""
        return sum(count for _, count in self.token_layout.values())

    @property
    def output_shape(self) -> tuple[int, int]:
        """Per-sample output shape `(T, token_dim)`."""
        return (self.token_count, self.token_dim)

    def forward(self, obs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Batched observation tensors `{key: (B, *spec.shape)}` -> tokens `(B, T, token_dim)`."""
        if self.validate:  # a frozen encoder's cached feature map stands in for its sensor (ppsmm.feature_cache)
            cached = {k for k in self.keys if k in obs and self.encoders[k].is_feature_map(obs[k])}
            validate_observation(obs, {k: s for k, s in self.specs.items() if k not in cached}, batched=True)
        tokens = []
        for index, key in enumerate(self.keys):
            out = self.encoders[key](obs[key])
            out = out.unsqueeze(1) if out.dim() == 2 else out  # (B, D) -> (B, 1, D)
            tokens.append(self.projections[key](out) + self.key_embedding[index])
        return torch.cat(tokens, dim=1)
