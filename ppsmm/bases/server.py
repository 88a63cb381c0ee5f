"""Serve a base policy for velocity queries over websockets (`ppsmm serve-base`, docs/design.md section 3).

One connection = one client. On connect the server sends the metadata (`wire.metadata_of`); then each binary
message is one request, answered by exactly one reply `{"ok": True, ...}` or `{"ok": False, "error": "..."}`:

    {"type": "encode", "obs": {key: (B, ...)}, "instruction": [str] * B}        -> {"context_id": str}
    {"type": "velocity", "x": (B, H, A) f32, "k": (B,) f32, "context_id": str}   -> {"v": (B, H, A) f32}
    {"type": "velocity_obs", "x", "k", "obs", "instruction"}                     -> {"v": (B, H, A) f32}

Access: a client is refused in the websocket handshake (HTTP 401/403, with a one-line reason) when the server has a
token (`auth.read_token`) and the client does not present it, and (HTTP 503) when `max_connections` clients are
already connected. A velocity that is not finite is an error reply, never data.

Encoded contexts stay on the server, per connection, in a small LRU, so a chunk's observations are encoded once
and its 10 denoising steps send only `x` and `k` (as `LocalBase.velocity_fn` does locally). A malformed request of
any kind gets an error reply; the connection and the server keep going. The torch work runs in worker threads under
one lock, so the event loop keeps answering other clients (and websocket pings) while a forward pass runs.
"""
from __future__ import annotations

import asyncio
import concurrent.futures as cf
import hmac
import logging
import secrets
import signal
import threading
from collections import OrderedDict
from dataclasses import asdict
from typing import Any, Callable

import numpy as np
import torch
from websockets.asyncio.server import ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response
from websockets.protocol import State

from ppsmm.bases import wire
from ppsmm.bases.auth import TOKEN_ENV, TOKEN_FILE_ENV, check_bind
from ppsmm.bases.interface import BasePolicy, Context
from ppsmm.bases.requests import RequestError, ServerLimits, check_request

log = logging.getLogger(__name__)


class BaseServer:
    """Answers requests for one `BasePolicy`; `admit` and `handler` are the websockets handshake hook and
    connection handler. `token`: the shared secret clients must present (None: no authentication)."""

    def __init__(self, base: BasePolicy, limits: ServerLimits, workers: int = 4, token: str | None = None):
        self.base, self.limits, self._token = base, limits, token
        self._connections: set[ServerConnection] = set()  # admitted and not yet closed; event-loop thread only
        self._metadata = wire.pack(wire.metadata_of(base, asdict(limits)))
        self._model_lock = threading.Lock()
        threads = torch.get_num_threads()
        # Worker threads get the caller's torch thread count, so served results match local ones bit for bit.
        self._executor = cf.ThreadPoolExecutor(workers, thread_name_prefix="ppsmm-base",
                                               initializer=torch.set_num_threads, initargs=(threads,))

    def admit(self, connection: ServerConnection, request: Request) -> Response | None:
        """The handshake hook: refuse a missing or wrong token, then a client over `max_connections`."""
        if self._token is not None:
            given = request.headers.get("Authorization", "")
            if not given.startswith("Bearer "):
                return connection.respond(401, f"this base server requires a token: set ${TOKEN_ENV} or "
                                               f"${TOKEN_FILE_ENV} on the client\n")
            if not hmac.compare_digest(given[len("Bearer "):].encode(), self._token.encode()):
                return connection.respond(403, "this base server refused the token: the client's token differs "
                                               "from the server's\n")
        # A handshake that failed after admission never reaches `handler`; its closed connection is dropped here.
        self._connections = {c for c in self._connections if c.state is not State.CLOSED}
        if len(self._connections) >= self.limits.max_connections:
            log.warning("base server: refused a client, all %d connections in use", self.limits.max_connections)
            return connection.respond(503, f"base server busy: all max_connections={self.limits.max_connections} "
                                           "connections are in use; retry later or restart the server with a "
                                           "larger --max-connections\n")
        self._connections.add(connection)
        return None

    async def handler(self, connection: ServerConnection) -> None:
        contexts: OrderedDict[str, tuple[int, Context]] = OrderedDict()
        loop = asyncio.get_running_loop()
        try:
            await connection.send(self._metadata)
            while True:
                try:
                    message = await asyncio.wait_for(connection.recv(), self.limits.idle_seconds)
                except asyncio.TimeoutError:  # an idle client gives its slot back; it reconnects when it needs one
                    await connection.close(1000, f"idle for {self.limits.idle_seconds} s")
                    break
                # Requests of one connection are answered in order, so `contexts` is never touched concurrently.
                reply = await loop.run_in_executor(self._executor, self.answer, message, contexts)
                await connection.send(reply)
        except ConnectionClosed:
            pass  # the client went away (mid-request or abnormally); its contexts go with it
        finally:
            self._connections.discard(connection)

    def answer(self, message: bytes | str, contexts: OrderedDict[str, tuple[int, Context]]) -> bytes:
        """One request message -> one packed reply; never raises."""
        try:
            return wire.pack({"ok": True, **self._dispatch(message, contexts)})
        except RequestError as err:
            return wire.pack({"ok": False, "error": str(err), "code": err.code})
        except Exception as err:  # a bug or a base failure: report it to the client, keep serving
            log.exception("base server: request failed")
            return wire.pack({"ok": False, "error": f"internal error: {type(err).__name__}: {err}", "code": "internal"})

    def _dispatch(self, message: bytes | str, contexts: OrderedDict[str, tuple[int, Context]]) -> dict[str, Any]:
        if isinstance(message, str):
            raise RequestError(f"message: expected binary msgpack, got a text frame of {len(message)} characters")
        if len(message) > self.limits.max_message_bytes:
            raise RequestError(f"message: expected at most max_message_bytes={self.limits.max_message_bytes} "
                               f"bytes, got {len(message)}")
        try:
            request = wire.unpack(message)
        except wire.WireError as err:
            raise RequestError(str(err)) from None
        kind = check_request(request, self.base, self.limits)
        if kind == "encode":
            return {"context_id": self._encode(request, contexts)}
        if kind == "velocity":
            batch, context = self._context(request, contexts)
            return {"v": self._velocity(request, context, batch)}
        context = self._model(self.base.encode, request["obs"], request["instruction"])
        return {"v": self._velocity(request, context, len(request["instruction"]))}

    def _model(self, fn: Callable[..., Any], *args: Any) -> Any:
        with self._model_lock:
            return fn(*args)

    def _encode(self, request: dict[str, Any], contexts: OrderedDict[str, tuple[int, Context]]) -> str:
        context = self._model(self.base.encode, request["obs"], request["instruction"])
        # Random ids: an id from an older connection or server run can never name another client's context.
        context_id = secrets.token_hex(8)
        contexts[context_id] = (len(request["instruction"]), context)
        while len(contexts) > self.limits.max_contexts:
            contexts.popitem(last=False)
        return context_id

    def _context(self, request: dict[str, Any], contexts: OrderedDict[str, tuple[int, Context]]) -> tuple[int, Context]:
        context_id = request["context_id"]
        if context_id not in contexts:
            raise RequestError(f"context_id: expected one of this connection's {len(contexts)} live contexts "
                               f"(the last {self.limits.max_contexts} encoded), got {context_id!r}",
                               code=wire.UNKNOWN_CONTEXT)
        contexts.move_to_end(context_id)
        return contexts[context_id]

    def _velocity(self, request: dict[str, Any], context: Context, batch: int) -> np.ndarray:
        x, k = request["x"], request["k"]
        if x.shape[0] != batch:
            raise RequestError(f"x: expected batch size {batch} (as the encoded observation), got {x.shape[0]}")
        v = self._model(self.base.velocity_from, torch.from_numpy(x), torch.from_numpy(k), context)
        v = v.detach().to(torch.float32).cpu().numpy()
        bad = int((~np.isfinite(v)).sum())
        if bad:  # e.g. an x near the float32 range overflows inside the network
            raise RequestError(f"v: the base returned {bad} non-finite values of {v.size} for x in "
                               f"[{x.min():.3g}, {x.max():.3g}]; expected finite velocities", code="non_finite")
        return v

    def close(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)


def url_of(host: str, port: int) -> str:
    """The `ws://` URL clients use for `host:port` (IPv6 literals in brackets)."""
    return f"ws://[{host}]:{port}" if ":" in host else f"ws://{host}:{port}"


async def serve_until(server: BaseServer, host: str, port: int, stop: asyncio.Event,
                      on_ready: Callable[[int], None] | None = None) -> None:
    """Serve on `host:port` (port 0: any free port, reported to `on_ready`) until `stop` is set, then close
    every connection and return."""
    # The websockets size cap is a hard backstop (it drops the connection); below it, the app-level check in
    # `BaseServer.answer` replies with an error instead, which is what a client can act on.
    async with serve(server.handler, host, port, max_size=2 * server.limits.max_message_bytes,
                     compression=None, process_request=server.admit) as ws_server:
        if on_ready is not None:
            on_ready(ws_server.sockets[0].getsockname()[1])
        await stop.wait()
        ws_server.close()
        await ws_server.wait_closed()


def serve_forever(server: BaseServer, host: str, port: int, on_ready: Callable[[int], None] | None = None) -> None:
    """Block serving until SIGINT or SIGTERM, then shut down gracefully (main thread only)."""
    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        await serve_until(server, host, port, stop, on_ready)

    try:
        asyncio.run(main())
    finally:
        server.close()


class ServerThread:
    """A base server on a background thread (tests, notebooks, `ppsmm.bases.latency`): `url`, then `stop()`."""

    def __init__(self, base: BasePolicy, host: str = "127.0.0.1", port: int = 0, limits: ServerLimits | None = None,
                 start_timeout: float = 10.0, token: str | None = None, allow_remote: bool = False):
        check_bind(host, allow_remote)
        self.server = BaseServer(base, limits or ServerLimits.for_base(base), token=token)
        self.host, self._ready = host, threading.Event()
        self._failure: BaseException | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._run, args=(port,), name="ppsmm-base-server", daemon=True)
        self._thread.start()
        if not self._ready.wait(start_timeout):
            raise TimeoutError(f"base server on {host}:{port} did not start within {start_timeout} s")
        if self._failure is not None:
            raise self._failure

    def _run(self, port: int) -> None:
        async def main() -> None:
            self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
            await serve_until(self.server, self.host, port, self._stop, self._started)

        try:
            asyncio.run(main())
        except BaseException as err:  # reported to the constructor (e.g. port in use)
            self._failure = err
            self._ready.set()

    def _started(self, port: int) -> None:
        self.port = port
        self._ready.set()

    @property
    def url(self) -> str:
        return url_of(self.host, self.port)

    def stop(self, timeout: float = 10.0) -> None:
        """Close every connection and the listening socket; the port is free again afterwards."""
        if self._loop is not None and self._stop is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(timeout)
        self.server.close()
