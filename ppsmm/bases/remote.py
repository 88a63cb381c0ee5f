"""`RemoteBase`: the base policy behind `ppsmm serve-base`, queried over websockets (protocol in `server.py`).

Synchronous, like the rest of ppsmm. Every call waits at most `timeout` seconds for its reply. When the connection
is found closed (the server restarted), the client reconnects once, retrying for up to `timeout`, and re-sends;
context ids do not survive a restart, so `encode` handles keep their observation and are re-encoded transparently.
A server with a token (`auth.read_token`) needs the same token on the client: `$PPSMM_SERVE_TOKEN` or the file named
by `$PPSMM_SERVE_TOKEN_FILE`.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence
from urllib.parse import urlsplit

import numpy as np
import torch
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus, InvalidURI
from websockets.sync.client import ClientConnection, connect

from ppsmm.bases import wire
from ppsmm.bases.auth import read_token
from ppsmm.bases.interface import BasePolicy, Context
from ppsmm.registry import BASES
from ppsmm.specs import SpecError

REPLY_MAX_BYTES = 64 * 2**20  # replies are velocity chunks (~60 KB at B=256); the cap only guards against garbage
RETRY_SECONDS = 0.1
BUSY = 503  # the server's "all connections in use" status: worth retrying, unlike a refused token


class RefusedError(ConnectionError):
    """The server refused the handshake (`status` 401/403: token, 503: connection cap); the message is its reason."""

    def __init__(self, message: str, status: int):
        super().__init__(message)
        self.status = status


class BaseChanged(ConnectionError):
    """The server behind the address answers as another base than the one this client first connected to."""


def check_url(spec: str) -> str:
    """`ws://HOST:PORT` (an optional trailing `/`), or a one-line ValueError naming what is wrong."""
    expected = f"base {spec!r}: expected ws://HOST:PORT (a server started by `ppsmm serve-base`)"
    try:
        parts = urlsplit(spec)
        port = parts.port
    except ValueError:  # urlsplit refuses a port that is not a number in 0..65535
        raise ValueError(f"{expected}, got a port outside 1..65535") from None
    problems = [(parts.scheme != "ws", f"scheme {parts.scheme!r}"), (not parts.hostname, "no host"),
                (port is None, "no port"), (port == 0, "port 0"),
                (parts.path not in ("", "/"), f"path {parts.path!r}"),
                (bool(parts.query or parts.fragment or "@" in parts.netloc), "a query, fragment or user part")]
    for wrong, what in problems:
        if wrong:
            raise ValueError(f"{expected}, got {what}")
    return spec


@dataclass
class RemoteContext:
    """What `RemoteBase.encode` returns: the server-side context id and, to re-encode after a reconnect or an LRU
    eviction, the observation `{key: (B, ...)}` and the B instructions it was made from."""

    obs: dict[str, np.ndarray]
    instruction: list[str]
    context_id: str | None = None
    connection: int = field(default=-1, repr=False)  # the client connection that holds `context_id`


def _numpy(name: str, value: Any) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy()
    if isinstance(value, np.ndarray):
        return value
    raise SpecError(f"{name}: expected a numpy array or torch tensor, got {type(value).__name__}")


def _float32(name: str, value: Any) -> np.ndarray:
    """`x` or `k` as a contiguous float32 array (the wire contract; the server refuses other dtypes)."""
    if isinstance(value, torch.Tensor):
        value = value.detach().to(torch.float32).cpu()
    return np.ascontiguousarray(_numpy(name, value), dtype=np.float32)


@BASES.register("remote")
class RemoteBase(BasePolicy):
    """A client of `ppsmm serve-base`; `RemoteBase("ws://127.0.0.1:8765", timeout=10.0)`.

    The BasePolicy attributes (action spec, schedule, sensor specs, action mean/std) come from the server's
    metadata; `limits` holds the server's `max_batch` and `max_message_bytes`. Server-side refusals raise
    ValueError with the server's message; no reply within `timeout` raises TimeoutError; a refused handshake
    (token, connection cap) raises RefusedError. `token`: the shared secret (default: `auth.read_token()`, from the
    environment). Thread-safe (one request in flight per client); use one client per thread for parallel queries.
    """

    schemes = ("ws",)
    serves_own_precision = True

    def __init__(self, url: str, timeout: float = 10.0, token: str | None = None):
        if not timeout > 0:
            raise ValueError(f"timeout: expected seconds > 0, got {timeout!r}")
        self.url, self.source, self.timeout = url, url, float(timeout)
        self._token = token if token is not None else read_token()
        self._lock = threading.Lock()
        self._connection: ClientConnection | None = None
        self._generation = 0
        self._identity: bytes | None = None
        self._connect(time.monotonic() + self.timeout)

    @classmethod
    def from_spec(cls, spec: str, bf16: bool = False) -> "RemoteBase":
        """`bf16` is the server's choice (`ppsmm serve-base --precision`), not the client's: `make_base` checks that
        it is the one asked for."""
        return cls(check_url(spec))

    def fingerprint(self) -> str:
        """The fingerprint the server reports for the base it serves (fixed for this client's lifetime)."""
        return self._fingerprint

    @property
    def bf16(self) -> bool:
        """Whether the server computes in bf16 (its metadata's `machine.precision`; fp32 from one that sends none)."""
        return bool(self._machine) and self._machine.get("precision") == "bf16"

    def machine(self) -> dict[str, Any] | None:
        """The float path the server computes on (its metadata's `machine`); None from a server that sends none."""
        return self._machine

    # ---- connection -------------------------------------------------------------------------------------------

    def _open(self, deadline: float) -> tuple[ClientConnection, dict[str, Any]]:
        """Handshake and read the metadata, both before `deadline`."""
        headers = {"Authorization": f"Bearer {self._token}"} if self._token is not None else None
        try:
            connection = connect(self.url, open_timeout=max(deadline - time.monotonic(), 0.01), close_timeout=1.0,
                                 max_size=REPLY_MAX_BYTES, compression=None, proxy=None, additional_headers=headers,
                                 legacy=True)  # a long-lived connection, not a `with` block
        except InvalidStatus as err:
            status, reason = err.response.status_code, err.response.body.decode("utf-8", "replace").strip()
            raise RefusedError(f"base server {self.url} refused the connection (HTTP {status}): "
                               f"{reason[:300] or 'no reason given'}", status) from None
        except InvalidURI as err:
            raise ValueError(f"base url: expected ws://HOST:PORT, got {self.url!r} ({err})") from None
        except TimeoutError:
            raise TimeoutError(f"base server {self.url}: no websocket handshake within {self.timeout} s") from None
        except (OSError, InvalidHandshake) as err:
            raise ConnectionError(f"no base server at {self.url}: {err}") from err
        try:
            meta = wire.unpack(connection.recv(timeout=max(deadline - time.monotonic(), 0.01)))
            wire.specs_from_metadata(meta)
        except TimeoutError:
            connection.close()
            raise TimeoutError(f"base server {self.url} sent no metadata within {self.timeout} s") from None
        except (ConnectionClosed, wire.WireError) as err:
            connection.close()
            raise ConnectionError(f"base server {self.url} sent no valid metadata: {err}") from None
        return connection, meta

    def _connect(self, deadline: float) -> None:
        connection, meta = self._open(deadline)
        # Everything but the limits must match across reconnects: a different base behind the same address would
        # silently break assumption A1 for proxies trained against the first one, and one served from another
        # machine would mix two float paths in one evaluation.
        identity = wire.pack({key: value for key, value in meta.items() if key != "limits"})
        if self._identity is not None and identity != self._identity:
            connection.close()
            raise BaseChanged(f"base server {self.url} now serves a different base than when this client "
                                  "connected (weights, specs, action normaliser or the machine it runs on changed)")
        if self._identity is None:
            self.action_spec, self.schedule, self.sensor_specs = wire.specs_from_metadata(meta)
            self.action_mean, self.action_std = meta["action_mean"], meta["action_std"]
            self._fingerprint, self._machine = meta["fingerprint"], meta.get("machine")
        self._identity, self.limits = identity, dict(meta["limits"])
        self._connection, self._generation = connection, self._generation + 1

    def _reconnect(self) -> None:
        """Drop the connection and open a new one, retrying a refused connection until `timeout` runs out."""
        self._drop()
        deadline = time.monotonic() + self.timeout
        while True:
            try:
                return self._connect(deadline)
            except ConnectionError as err:
                if isinstance(err, BaseChanged) or (isinstance(err, RefusedError) and err.status != BUSY):
                    raise  # another base, or a token problem, does not go away by waiting
                if time.monotonic() + RETRY_SECONDS >= deadline:
                    raise
                time.sleep(RETRY_SECONDS)

    def _drop(self) -> None:
        if self._connection is not None:
            self._connection.close()
            self._connection = None

    def close(self) -> None:
        with self._lock:
            self._drop()

    def __enter__(self) -> "RemoteBase":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- requests ---------------------------------------------------------------------------------------------

    def _roundtrip(self, message: bytes, kind: str) -> bytes:
        if self._connection is None:
            self._reconnect()
        self._connection.send(message)
        try:
            return self._connection.recv(timeout=self.timeout)
        except TimeoutError:
            self._drop()  # a late reply must not be read as the answer to the next request
            raise TimeoutError(f"base server {self.url} did not answer a {kind} request within {self.timeout} s") \
                from None

    def _call(self, request: dict[str, Any]) -> tuple[dict[str, Any], int]:
        """Send one request; returns the reply (ok or not) and the connection generation that answered it."""
        message = wire.pack(request)
        if len(message) > self.limits["max_message_bytes"]:
            raise ValueError(f"{request['type']} request: expected at most max_message_bytes="
                             f"{self.limits['max_message_bytes']} bytes, got {len(message)}; send a smaller batch")
        with self._lock:
            try:
                raw = self._roundtrip(message, request["type"])
            except ConnectionClosed:
                self._reconnect()
                try:
                    raw = self._roundtrip(message, request["type"])
                except ConnectionClosed as err:
                    self._drop()
                    raise ConnectionError(f"base server {self.url} closed the connection again: {err}") from None
            generation = self._generation
        reply = wire.unpack(raw)
        if not isinstance(reply, dict) or not isinstance(reply.get("ok"), bool):
            raise wire.WireError(f"reply from {self.url}: expected a map with 'ok', got {str(reply)[:80]}")
        return reply, generation

    def _checked(self, reply: dict[str, Any]) -> dict[str, Any]:
        if not reply["ok"]:
            raise ValueError(f"base server {self.url}: {reply.get('error')}")
        return reply

    def _velocity_reply(self, reply: dict[str, Any], x: np.ndarray) -> torch.Tensor:
        v = self._checked(reply).get("v")
        if not isinstance(v, np.ndarray) or v.shape != x.shape or v.dtype != np.float32:
            got = f"{v.dtype.name} {v.shape}" if isinstance(v, np.ndarray) else type(v).__name__
            raise wire.WireError(f"reply v from {self.url}: expected float32 {x.shape}, got {got}")
        return torch.from_numpy(v)

    # ---- BasePolicy -------------------------------------------------------------------------------------------

    def _obs_request(self, obs: Mapping[str, Any], instruction: Sequence[str]) -> dict[str, Any]:
        """Only the keys the base reads travel; a missing one is reported by the server by name."""
        arrays = {key: _numpy(f"obs[{key!r}]", obs[key]) for key in self.sensor_specs if key in obs}
        return {"obs": arrays, "instruction": [str(s) for s in instruction]}

    def _encode_into(self, handle: RemoteContext) -> None:
        reply, generation = self._call({"type": "encode", "obs": handle.obs, "instruction": handle.instruction})
        handle.context_id, handle.connection = self._checked(reply)["context_id"], generation

    def encode(self, obs: Mapping[str, Any], instruction: Sequence[str]) -> RemoteContext:
        """Encode `{key: (B, ...)}` and B instructions on the server once; returns the handle for `velocity_from`."""
        handle = RemoteContext(**self._obs_request(obs, instruction))
        self._encode_into(handle)
        return handle

    def velocity_from(self, x: torch.Tensor, k: torch.Tensor, context: Context) -> torch.Tensor:
        """`v_base(x (B, H, A), k (B,), handle) -> (B, H, A)` float32, re-encoding a handle the server lost."""
        if not isinstance(context, RemoteContext):
            raise TypeError(f"context: expected a RemoteContext from RemoteBase.encode, got {type(context).__name__}")
        xs, ks = _float32("x", x), _float32("k", k)
        for attempt in range(2):
            if context.context_id is None or context.connection != self._generation:
                self._encode_into(context)
            reply, _ = self._call({"type": "velocity", "x": xs, "k": ks, "context_id": context.context_id})
            if reply["ok"] or reply.get("code") != wire.UNKNOWN_CONTEXT or attempt:
                return self._velocity_reply(reply, xs)
            context.context_id = None  # evicted from the server's LRU, or the server restarted: encode again
        raise AssertionError("unreachable")

    def velocity(self, x: torch.Tensor, k: torch.Tensor, obs: Mapping[str, Any], instruction: Sequence[str]) -> torch.Tensor:
        """The stateless form in one round trip (`velocity_obs`): encodes `obs` on the server on every call."""
        xs, ks = _float32("x", x), _float32("k", k)
        reply, _ = self._call({"type": "velocity_obs", "x": xs, "k": ks, **self._obs_request(obs, instruction)})
        return self._velocity_reply(reply, xs)
