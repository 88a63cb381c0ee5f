"""What the served base accepts (`ppsmm.bases.server`): its limits, sent to every client in the metadata, and the
check of a decoded request against the base's specs and those limits. A request that fails raises `RequestError`,
which names the key, the expected and the actual value; the server answers it as an error reply."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from ppsmm.bases import wire
from ppsmm.bases.interface import BasePolicy
from ppsmm.fusion import validate_observation
from ppsmm.specs import SpecError

MAX_INSTRUCTION_CHARS = 1000
ENVELOPE_BYTES = 64 * 1024  # keys, headers and the instruction list's framing, on top of the array payload


@dataclass(frozen=True)
class ServerLimits:
    """Limits sent to every client in the metadata.

    Attributes:
        max_batch: most rows (B) one request may carry.
        max_message_bytes: largest request accepted; the default fits one `encode` at `max_batch`.
        max_contexts: encoded contexts kept per connection (least recently used is dropped first).
        max_instruction_chars: longest instruction string accepted.
        max_connections: clients served at once; one more is refused in the handshake (HTTP 503).
        idle_seconds: a connection that sends no request for this long is closed, so idle clients (authenticated
            or not) cannot hold every slot; the client reconnects on its next request.
    """

    max_batch: int
    max_message_bytes: int
    max_contexts: int = 16
    max_instruction_chars: int = MAX_INSTRUCTION_CHARS
    max_connections: int = 8
    idle_seconds: int = 300

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"ServerLimits.{name}: expected an int >= 1, got {value!r}")

    @classmethod
    def for_base(cls, base: BasePolicy, max_batch: int = 256, max_contexts: int = 16,
                 max_message_bytes: int | None = None, max_connections: int = 8,
                 idle_seconds: int = 300) -> "ServerLimits":
        """Derive the message limit from the base's sensor specs, so a full batch always fits (and no more)."""
        if max_message_bytes is None:
            obs = sum(math.prod(s.shape) * np.dtype(s.dtype).itemsize for s in base.sensor_specs.values())
            chunk = base.action_spec.horizon * base.action_spec.dim * 4 + 4
            text = 4 * MAX_INSTRUCTION_CHARS  # utf-8: at most 4 bytes a character
            max_message_bytes = max_batch * (obs + chunk + text) + ENVELOPE_BYTES
        return cls(max_batch, max_message_bytes, max_contexts, max_connections=max_connections,
                   idle_seconds=idle_seconds)


class RequestError(ValueError):
    """A request the server refuses; `code` lets a client tell "re-encode" (`wire.UNKNOWN_CONTEXT`) from misuse."""

    def __init__(self, message: str, code: str = "bad_request"):
        super().__init__(message)
        self.code = code


REQUEST_KEYS = {"encode": ("obs", "instruction"), "velocity": ("x", "k", "context_id"),
                "velocity_obs": ("x", "k", "obs", "instruction")}
assert tuple(REQUEST_KEYS) == wire.REQUEST_TYPES


def check_request(request: Any, base: BasePolicy, limits: ServerLimits) -> str:
    """Validate a decoded request against the base's specs and the limits; returns its type, raises RequestError."""
    if not isinstance(request, dict):
        raise RequestError(f"request: expected a map with a 'type' key, got {type(request).__name__}")
    kind = request.get("type")
    if kind not in REQUEST_KEYS:
        raise RequestError(f"request type: expected one of {list(REQUEST_KEYS)}, got {kind!r}")
    expected = sorted({"type", *REQUEST_KEYS[kind]})
    got = sorted(str(key) for key in request)
    missing = [key for key in expected if key not in request]
    if missing:
        raise RequestError(f"{kind} request is missing key {missing[0]!r}: expected keys {expected}, got {got}")
    if len(got) != len(expected):
        raise RequestError(f"{kind} request has unknown keys {sorted(set(got) - set(expected))}: "
                           f"expected keys {expected}")
    batch = _check_obs(request["obs"], request["instruction"], base, limits) if "obs" in request else None
    if "x" in request:
        _check_chunk(request["x"], request["k"], base, limits, batch)
    if "context_id" in request and not isinstance(request["context_id"], str):
        raise RequestError(f"context_id: expected a string, got {type(request['context_id']).__name__}")
    return kind


def _check_batch(name: str, size: int, limits: ServerLimits) -> None:
    if not 1 <= size <= limits.max_batch:
        raise RequestError(f"{name}: expected batch size in [1, max_batch={limits.max_batch}], got {size}")


def _check_obs(obs: Any, instruction: Any, base: BasePolicy, limits: ServerLimits) -> int:
    """Observation and instructions; returns their batch size B."""
    if not isinstance(obs, dict):
        raise RequestError(f"obs: expected a map of arrays, got {type(obs).__name__}")
    if not isinstance(instruction, list) or not all(isinstance(s, str) for s in instruction):
        raise RequestError(f"instruction: expected a list of strings, got {type(instruction).__name__}")
    batch = len(instruction)
    _check_batch("instruction", batch, limits)
    longest = max(len(s) for s in instruction)
    if longest > limits.max_instruction_chars:
        raise RequestError(f"instruction: expected at most {limits.max_instruction_chars} characters, got {longest}")
    try:
        validate_observation(obs, base.sensor_specs, batched=True)
    except SpecError as err:
        raise RequestError(str(err)) from None
    for key in base.sensor_specs:
        if obs[key].shape[0] != batch:
            raise RequestError(f"obs[{key!r}]: expected batch size {batch} (len(instruction)), got {obs[key].shape[0]}")
    return batch


def _check_array(name: str, value: Any, shape: tuple[int, ...]) -> None:
    """A float32 array of exactly `shape` with finite values."""
    if not isinstance(value, np.ndarray):
        raise RequestError(f"{name}: expected a float32 array, got {type(value).__name__}")
    if value.shape != shape:
        raise RequestError(f"{name}: expected shape {shape}, got {value.shape}")
    if value.dtype != np.float32:
        raise RequestError(f"{name}: expected dtype float32, got {value.dtype.name}")
    bad = int((~np.isfinite(value)).sum())
    if bad:
        raise RequestError(f"{name}: expected finite values, got {bad} NaN/Inf of {value.size}")


def _check_chunk(x: Any, k: Any, base: BasePolicy, limits: ServerLimits, batch: int | None) -> None:
    """`x (B, H, A)` and `k (B,)` in [0, 1]; B matches the observation's batch when one is sent along."""
    spec = base.action_spec
    if not isinstance(x, np.ndarray) or x.ndim != 3:
        got = f"shape {x.shape}" if isinstance(x, np.ndarray) else type(x).__name__
        raise RequestError(f"x: expected a float32 array of shape (B, {spec.horizon}, {spec.dim}), got {got}")
    size = x.shape[0]
    _check_batch("x", size, limits)
    _check_array("x", x, (size, spec.horizon, spec.dim))
    if batch is not None and size != batch:
        raise RequestError(f"x: expected batch size {batch} (as obs), got {size}")
    _check_array("k", k, (size,))
    if k.min() < 0.0 or k.max() > 1.0:
        raise RequestError(f"k: expected flow times in [0, 1], got [{k.min():.4g}, {k.max():.4g}]")
