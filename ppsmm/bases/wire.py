"""The served base's wire format, shared by `server.py` and `remote.py`.

Messages are msgpack maps; numpy arrays travel as `{"__ndarray__": True, "dtype": "float32", "shape": [B, H, A],
"data": <raw little-endian bytes>}` (the openpi msgpack-numpy convention). Decoding trusts nothing: only plain
numeric dtypes are accepted (never `object`, which would unpickle), and the byte count must match the shape.

The metadata sent on connect carries what a client needs to stand in for the base (assumption A1: the same action
spec and schedule as the proxies), the served base's fingerprint (so a run can tell which weights it was trained
against), plus the server's limits.
"""
from __future__ import annotations

import math
from typing import Any, Mapping

import msgpack
import numpy as np

from ppsmm.bases.interface import BasePolicy
from ppsmm.specs import ActionSpec, FlowSchedule, SensorSpec, spec_from_dict

PROTOCOL = "ppsmm.base.v1"
REQUEST_TYPES = ("encode", "velocity", "velocity_obs")
UNKNOWN_CONTEXT = "unknown_context"
"""Error `code` for a context id the connection does not hold (evicted, or from before a reconnect)."""

# Fixed-size numeric kinds only: bool, signed/unsigned ints, floats. Complex and object dtypes are refused.
ALLOWED_DTYPES = frozenset(np.dtype(t).name for t in (
    "bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64", "float16", "float32", "float64"))
MAX_NDIM = 8


class WireError(ValueError):
    """A message that is not valid msgpack or holds a malformed array; the message says which part."""


def _encode_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.name not in ALLOWED_DTYPES:
            raise WireError(f"cannot send an array of dtype {obj.dtype.name}; expected one of {sorted(ALLOWED_DTYPES)}")
        little = np.ascontiguousarray(obj, dtype=obj.dtype.newbyteorder("<"))
        return {"__ndarray__": True, "dtype": obj.dtype.name, "shape": list(obj.shape), "data": little.tobytes()}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__} on the wire")


def _array_from(d: dict[str, Any]) -> np.ndarray:
    dtype, shape, data = d.get("dtype"), d.get("shape"), d.get("data")
    if dtype not in ALLOWED_DTYPES:
        raise WireError(f"array dtype: expected one of {sorted(ALLOWED_DTYPES)}, got {dtype!r}")
    if (not isinstance(shape, list) or len(shape) > MAX_NDIM
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)):
        raise WireError(f"array shape: expected a list of at most {MAX_NDIM} non-negative ints, got {shape!r}")
    if not isinstance(data, bytes):
        raise WireError(f"array data: expected bytes, got {type(data).__name__}")
    expected = math.prod(shape) * np.dtype(dtype).itemsize
    if len(data) != expected:
        raise WireError(f"array data: expected {expected} bytes for {dtype} {tuple(shape)}, got {len(data)}")
    # Copy: frombuffer is read-only and aliases the message, torch.from_numpy would warn on it.
    return np.frombuffer(data, dtype=np.dtype(dtype).newbyteorder("<")).astype(dtype).reshape(shape)


def _decode_hook(d: dict[str, Any]) -> Any:
    return _array_from(d) if d.get("__ndarray__") is True else d


def pack(obj: Any) -> bytes:
    """Encode a message (dicts, lists, str, numbers, bytes, numpy arrays) to msgpack bytes."""
    return msgpack.packb(obj, default=_encode_default, use_bin_type=True)


def unpack(data: bytes) -> Any:
    """Decode msgpack bytes; anything that is not a valid message raises WireError (never another type)."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError(f"expected a binary msgpack message, got {type(data).__name__}")
    try:
        return msgpack.unpackb(data, object_hook=_decode_hook, raw=False)
    except WireError:
        raise
    except Exception as err:  # msgpack raises several unrelated types on garbage (ExtraData, FormatError, ...)
        raise WireError(f"message is not valid msgpack ({type(err).__name__}: {err})") from None


def metadata_of(base: BasePolicy, limits: Mapping[str, int]) -> dict[str, Any]:
    """What the server sends on connect: the base's specs, action normaliser, fingerprint, the float path it
    computes on (`machine`, for the client's evaluation keys) and the server's limits."""
    return {
        "protocol": PROTOCOL,
        "fingerprint": base.fingerprint(),
        "machine": base.machine(),
        "action_spec": dict(vars(base.action_spec)),
        "schedule": dict(vars(base.schedule)),
        "sensor_specs": {key: spec.to_dict() for key, spec in base.sensor_specs.items()},
        "action_mean": np.asarray(base.action_mean, dtype=np.float32),
        "action_std": np.asarray(base.action_std, dtype=np.float32),
        "limits": dict(limits),
    }


def specs_from_metadata(meta: Mapping[str, Any]) -> tuple[ActionSpec, FlowSchedule, dict[str, SensorSpec]]:
    """The client's side of `metadata_of`; a server speaking another protocol raises WireError."""
    if not isinstance(meta, Mapping) or meta.get("protocol") != PROTOCOL:
        got = meta.get("protocol") if isinstance(meta, Mapping) else type(meta).__name__
        raise WireError(f"metadata protocol: expected {PROTOCOL!r}, got {got!r}")
    if not isinstance(meta.get("fingerprint"), str) or not meta["fingerprint"]:
        raise WireError(f"metadata fingerprint: expected a non-empty string, got {meta.get('fingerprint')!r}")
    sensors = {key: SensorSpec.from_dict(d) for key, d in meta["sensor_specs"].items()}
    return spec_from_dict(ActionSpec, meta["action_spec"]), spec_from_dict(FlowSchedule, meta["schedule"]), sensors
