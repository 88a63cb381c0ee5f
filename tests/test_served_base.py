"""The served base (`ppsmm serve-base`) and its client `RemoteBase`, against the local base on a tiny checkpoint.

Servers run on free loopback ports, in a background thread (`ServerThread`) or, for the signal test, a subprocess.
"""
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import torch
from websockets.sync.client import connect
from websockets.sync.server import serve as sync_serve

from ppsmm.bases import LocalBase, RemoteBase, wire
from ppsmm.bases.auth import TOKEN_ENV, TOKEN_FILE_ENV, is_loopback, read_token
from ppsmm.bases.latency import fake_obs
from ppsmm.bases.remote import RefusedError
from ppsmm.bases.server import ServerLimits, ServerThread
from ppsmm.commands.serve_base import warn_if_exposed
from ppsmm.registry import BASES

INSTRUCTION = "pick up the blue phone"


@pytest.fixture(scope="module")
def base_path(tiny_base):
    return tiny_base


@pytest.fixture(scope="module")
def small_server(local):
    """Tight limits, so oversized batches and messages are cheap to provoke."""
    running = ServerThread(local, limits=ServerLimits.for_base(local, max_batch=4, max_contexts=2))
    yield running
    running.stop()


def chunk(batch: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(batch, 15, 4, generator=g), torch.rand(batch, generator=g)


def test_registered_as_remote():
    assert BASES.get("remote") is RemoteBase


def test_metadata_matches_local(server, local):
    with RemoteBase(server.url, timeout=10.0) as remote:
        assert remote.action_spec == local.action_spec and remote.schedule == local.schedule
        assert remote.sensor_specs == local.sensor_specs
        np.testing.assert_array_equal(remote.action_mean, local.action_mean)
        np.testing.assert_array_equal(remote.action_std, local.action_std)
        assert remote.limits["max_batch"] == 256
        assert remote.machine() == local.machine() and remote.machine()["device"] == "cpu"  # the server's float path


def test_served_velocities_equal_local_bit_for_bit(server, local):
    obs, instruction = fake_obs(local.sensor_specs, 5, seed=1), [INSTRUCTION] * 5
    with RemoteBase(server.url, timeout=10.0) as remote:
        served_fn, local_fn = remote.velocity_fn(obs, instruction), local.velocity_fn(obs, instruction)
        for seed in range(3):
            x, k = chunk(5, seed)
            assert torch.equal(served_fn(x, k), local_fn(x, k))
            assert torch.equal(remote.velocity(x, k, obs, instruction), local.velocity(x, k, obs, instruction))
        noise = chunk(5, 9)[0]
        assert torch.equal(remote.sample(obs, instruction, noise), local.sample(obs, instruction, noise))


@pytest.mark.parametrize("requests", [20, pytest.param(200, marks=pytest.mark.slow)])  # 200: ~20 s on 2 cores
def test_concurrent_clients_all_correct(server, local, requests):
    clients = 8
    cases = []
    for c in range(clients):
        obs, instruction = fake_obs(local.sensor_specs, 2, seed=100 + c), [INSTRUCTION] * 2
        xs = [chunk(2, 10 * c + i) for i in range(3)]
        fn = local.velocity_fn(obs, instruction)
        cases.append((obs, instruction, xs, [fn(x, k) for x, k in xs]))
    failures: list[str] = []

    def client(c: int) -> None:
        obs, instruction, xs, expected = cases[c]
        try:
            with RemoteBase(server.url, timeout=30.0) as remote:
                fn = remote.velocity_fn(obs, instruction)
                for i in range(requests):
                    x, k = xs[i % len(xs)]
                    if not torch.equal(fn(x, k), expected[i % len(xs)]):
                        failures.append(f"client {c} request {i}: wrong velocity")
        except Exception as err:  # collected: an assert inside a thread would not fail the test
            failures.append(f"client {c}: {type(err).__name__}: {err}")

    threads = [threading.Thread(target=client, args=(c,)) for c in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not any(t.is_alive() for t in threads), "clients still running after 120 s"
    assert failures == []


def _valid_velocity_obs(local, batch: int = 2) -> dict:
    x, k = chunk(batch, 0)
    return {"type": "velocity_obs", "x": x.numpy(), "k": k.numpy(),
            "obs": fake_obs(local.sensor_specs, batch), "instruction": [INSTRUCTION] * batch}


def _malformed(local, case: str) -> bytes | str:
    request = _valid_velocity_obs(local)
    if case == "garbage":
        return b"\xc1\x00not msgpack\xff"
    if case == "text frame":
        return "hello"
    if case == "oversized message":
        return wire.pack({"type": "encode", "pad": bytes(ServerLimits.for_base(local, max_batch=4).max_message_bytes)})
    if case == "unknown type":
        request["type"] = "teleport"
    elif case == "missing key":
        del request["k"]
    elif case == "wrong shape":
        request["x"] = request["x"][:, :7]
    elif case == "nan in x":
        request["x"][0, 3, 1] = np.nan
    elif case == "oversized batch":
        request = _valid_velocity_obs(local, batch=5)
    elif case == "wrong dtype":
        request["k"] = request["k"].astype(np.float64)
    elif case == "bad obs":
        request["obs"]["rgb/front"] = request["obs"]["rgb/front"][:, :32]
    elif case == "unknown context":
        request = {"type": "velocity", "x": request["x"], "k": request["k"], "context_id": "deadbeef"}
    return wire.pack(request)


MALFORMED = {  # case -> words the error must contain
    "garbage": "not valid msgpack", "text frame": "expected binary msgpack",
    "oversized message": "max_message_bytes", "unknown type": "'teleport'", "missing key": "missing key 'k'",
    "wrong shape": "x: expected shape (2, 15, 4), got (2, 7, 4)", "nan in x": "x: expected finite values, got 1",
    "oversized batch": "max_batch=4], got 5", "wrong dtype": "k: expected dtype float32, got float64",
    "bad obs": "obs['rgb/front']: expected shape", "unknown context": "'deadbeef'",
}


@pytest.mark.parametrize("case", list(MALFORMED))
def test_malformed_request_gets_error_reply_and_server_keeps_serving(small_server, local, case):
    with connect(small_server.url, open_timeout=5, compression=None, proxy=None, max_size=None) as ws:
        wire.unpack(ws.recv(timeout=5))  # metadata
        ws.send(_malformed(local, case))
        reply = wire.unpack(ws.recv(timeout=10))
        assert reply["ok"] is False and MALFORMED[case] in reply["error"], reply
        ws.send(wire.pack(_valid_velocity_obs(local)))
        reply = wire.unpack(ws.recv(timeout=10))
        assert reply["ok"] is True and reply["v"].shape == (2, 15, 4)


def test_server_error_is_a_value_error_naming_the_key(server, local):
    obs = fake_obs(local.sensor_specs, 2)
    obs["state/ee"] = obs["state/ee"].astype(np.float64)
    with RemoteBase(server.url, timeout=10.0) as remote:
        with pytest.raises(ValueError, match=r"obs\['state/ee'\]: expected dtype float32, got float64"):
            remote.encode(obs, [INSTRUCTION] * 2)


def test_evicted_context_is_reencoded_transparently(small_server, local):
    """max_contexts=2: the first of three handles is evicted on the server and must still answer correctly."""
    with RemoteBase(small_server.url, timeout=10.0) as remote:
        obs = [fake_obs(local.sensor_specs, 1, seed=s) for s in range(3)]
        handles = [remote.encode(o, [INSTRUCTION]) for o in obs]
        x, k = chunk(1, 3)
        expected = local.velocity_from(x, k, local.encode(obs[0], [INSTRUCTION]))
        first_id = handles[0].context_id
        assert torch.equal(remote.velocity_from(x, k, handles[0]), expected)
        assert handles[0].context_id != first_id


def test_client_reconnects_after_server_restart(local):
    first = ServerThread(local)
    port = first.port
    obs, instruction = fake_obs(local.sensor_specs, 2, seed=7), [INSTRUCTION] * 2
    x, k = chunk(2, 7)
    expected = local.velocity_fn(obs, instruction)(x, k)
    with RemoteBase(first.url, timeout=10.0) as remote:
        fn = remote.velocity_fn(obs, instruction)
        assert torch.equal(fn(x, k), expected)
        first.stop()
        second = ServerThread(local, port=port)
        try:
            assert torch.equal(fn(x, k), expected)  # the old context id died with the first server
            assert torch.equal(remote.velocity(x, k, obs, instruction), expected)
        finally:
            second.stop()


def test_no_server_is_a_connection_error(local):
    probe = ServerThread(local)
    url = probe.url
    probe.stop()
    with pytest.raises(ConnectionError, match="no base server"):
        RemoteBase(url, timeout=0.5)


class SilentServer:
    """A websockets server that reads every message and never answers (optionally after sending `greeting`)."""

    def __init__(self, greeting: bytes | None = None, port: int = 0):
        def handler(ws) -> None:
            if greeting is not None:
                ws.send(greeting)
            for _ in ws:
                pass

        self.server = sync_serve(handler, "127.0.0.1", port, compression=None)
        self.url = f"ws://127.0.0.1:{self.server.socket.getsockname()[1]}"
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()

    def __enter__(self) -> "SilentServer":
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.shutdown()
        self.thread.join(5)


def test_client_times_out_on_a_silent_server():
    with SilentServer() as silent:
        start = time.monotonic()
        with pytest.raises(TimeoutError, match="sent no metadata within 0.5 s"):
            RemoteBase(silent.url, timeout=0.5)
        assert time.monotonic() - start < 2.0


def test_request_times_out_when_server_stops_answering(local):
    metadata = wire.pack(wire.metadata_of(local, vars(ServerLimits.for_base(local))))
    with SilentServer(greeting=metadata) as silent:
        remote = RemoteBase(silent.url, timeout=0.5)
        start = time.monotonic()
        with pytest.raises(TimeoutError, match="did not answer a encode request within 0.5 s"):
            remote.encode(fake_obs(local.sensor_specs, 1), [INSTRUCTION])
        assert time.monotonic() - start < 2.0
        remote.close()


SERVE_SCRIPT = """
import argparse, sys
from ppsmm.plugins import load_builtins
from ppsmm.commands import serve_base
load_builtins()
parser = argparse.ArgumentParser()
serve_base.add_arguments(parser, "serve-base")
sys.exit(serve_base.run(parser.parse_args(sys.argv[1:])))
"""


def test_serve_base_command_prints_address_and_stops_on_sigterm(base_path, local):
    process = subprocess.Popen([sys.executable, "-c", SERVE_SCRIPT, "--base", str(base_path), "--port", "0"],
                               stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        line = process.stdout.readline()  # blocks until the server is up (bounded by the test timeout)
        assert line.startswith("serving base") and "ws://127.0.0.1:" in line, line
        url = line.split(" at ", 1)[1].split()[0]
        obs, x, k = fake_obs(local.sensor_specs, 1), *chunk(1, 0)
        with RemoteBase(url, timeout=60.0) as remote:  # a fresh process's first forward pass, on a busy machine
            # Another process may pick other CPU kernels (its thread settings come from the environment, e.g.
            # OMP_NUM_THREADS), so agreement to rounding here; the in-process server tests above are bit-exact.
            torch.testing.assert_close(remote.velocity(x, k, obs, [INSTRUCTION]),
                                       local.velocity(x, k, obs, [INSTRUCTION]), atol=1e-5, rtol=1e-5)
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=15) == 0
        assert "base server stopped" in process.stdout.read()
    finally:
        if process.poll() is None:
            process.kill()


def test_reconnect_to_a_different_base_is_refused(local):
    """(A1) proxies were built against the first base's specs; a changed base behind the address must not pass."""
    first = ServerThread(local)
    # A generous handshake deadline: the test is about the identity check, and on a loaded 2-core machine (the
    # bench beside the tests) the reconnect handshake once took over 2 s. Passing never waits for it.
    remote = RemoteBase(first.url, timeout=10.0)
    first.stop()
    changed = wire.metadata_of(local, vars(ServerLimits.for_base(local)))
    changed["action_mean"] = changed["action_mean"] + 1.0
    with SilentServer(greeting=wire.pack(changed), port=first.port):
        start = time.monotonic()
        with pytest.raises(ConnectionError, match="now serves a different base"):
            remote.encode(fake_obs(local.sensor_specs, 1), [INSTRUCTION])
        assert time.monotonic() - start < 5.0  # said at once: another base is not retried for the whole timeout
    remote.close()


# ---- hardening: non-finite outputs, token, connection cap, bind address, port -----------------------------------

def test_non_finite_velocity_is_an_error_reply(server, local):
    """x near the float32 limit overflows inside the network: the reply says so instead of sending NaN/Inf."""
    request = _valid_velocity_obs(local)
    request["x"] = np.full_like(request["x"], 3e38)
    with connect(server.url, open_timeout=5, compression=None, proxy=None, max_size=None) as ws:
        wire.unpack(ws.recv(timeout=5))
        ws.send(wire.pack(request))
        reply = wire.unpack(ws.recv(timeout=10))
    assert reply["ok"] is False and reply["code"] == "non_finite" and "non-finite values" in reply["error"]
    with RemoteBase(server.url, timeout=10.0) as remote:
        x = torch.full((1, 15, 4), 3e38)
        with pytest.raises(ValueError, match="the base returned .* non-finite values"):
            remote.velocity(x, torch.ones(1), fake_obs(local.sensor_specs, 1), [INSTRUCTION])


TOKEN = "correct-horse-battery"


@pytest.fixture()
def no_token_env(monkeypatch):
    monkeypatch.delenv(TOKEN_ENV, raising=False)
    monkeypatch.delenv(TOKEN_FILE_ENV, raising=False)
    return monkeypatch


@pytest.fixture(scope="module")
def token_server(local):
    running = ServerThread(local, token=TOKEN)
    yield running
    running.stop()


def test_token_required(token_server, no_token_env):
    with pytest.raises(RefusedError, match=r"refused the connection \(HTTP 401\): this base server requires a "
                                           r"token: set \$PPSMM_SERVE_TOKEN") as err:
        RemoteBase(token_server.url, timeout=5.0)
    assert err.value.status == 401


def test_wrong_token_refused(token_server, no_token_env):
    no_token_env.setenv(TOKEN_ENV, "wrong-token-123")
    with pytest.raises(RefusedError, match=r"HTTP 403\): this base server refused the token"):
        RemoteBase(token_server.url, timeout=5.0)


@pytest.mark.parametrize("how", ["env", "file"])
def test_right_token_from_env_or_file_is_served(token_server, local, no_token_env, tmp_path, how):
    if how == "env":
        no_token_env.setenv(TOKEN_ENV, TOKEN)
    else:
        (tmp_path / "token").write_text(TOKEN + "\n")
        no_token_env.setenv(TOKEN_FILE_ENV, str(tmp_path / "token"))
    obs, x, k = fake_obs(local.sensor_specs, 1), *chunk(1, 2)
    with RemoteBase(token_server.url, timeout=5.0) as remote:
        assert torch.equal(remote.velocity(x, k, obs, [INSTRUCTION]), local.velocity(x, k, obs, [INSTRUCTION]))


@pytest.mark.parametrize("content, words", [("", "got 0 characters"), ("two words here", "without spaces"),
                                            (None, "expected a readable UTF-8 token file")])
def test_bad_token_file_is_a_one_line_error(tmp_path, content, words):
    path = tmp_path / "token"
    if content is not None:
        path.write_text(content)
    with pytest.raises(ValueError, match=words) as err:
        read_token(path)
    assert str(err.value).startswith(f"--token-file {str(path)!r}") and "\n" not in str(err.value)


def test_extra_client_over_the_cap_is_refused(local, no_token_env):
    capped = ServerThread(local, limits=ServerLimits.for_base(local, max_connections=2))
    try:
        first, second = RemoteBase(capped.url, timeout=5.0), RemoteBase(capped.url, timeout=5.0)
        with pytest.raises(RefusedError, match=r"HTTP 503\): base server busy: all max_connections=2 connections "
                                               r"are in use") as err:
            RemoteBase(capped.url, timeout=5.0)
        assert err.value.status == 503
        first.close()
        deadline = time.monotonic() + 5.0  # the server frees the slot once it has seen the close
        while True:
            try:
                RemoteBase(capped.url, timeout=5.0).close()
                break
            except RefusedError:
                assert time.monotonic() < deadline, "slot of a closed client was never freed"
                time.sleep(0.05)
        second.close()
    finally:
        capped.stop()


def test_an_idle_client_gives_its_slot_back_and_reconnects_on_its_next_request(local, no_token_env):
    """Idle authenticated clients once held their slots forever; now the server closes a silent connection after
    `idle_seconds`, another client gets the slot, and the idle one reconnects transparently when it asks again."""
    import numpy as np

    capped = ServerThread(local, limits=ServerLimits.for_base(local, max_connections=1, idle_seconds=1))
    try:
        idle = RemoteBase(capped.url, timeout=5.0)
        deadline = time.monotonic() + 10.0
        while True:  # the slot frees once the idle connection is closed (after ~1 s)
            try:
                other = RemoteBase(capped.url, timeout=5.0)
                break
            except RefusedError:
                assert time.monotonic() < deadline, "an idle connection kept its slot"
                time.sleep(0.2)
        obs = {k: np.zeros((1, *s.shape), dtype=s.dtype) for k, s in local.sensor_specs.items()}
        x, k = torch.zeros(1, local.action_spec.horizon, local.action_spec.dim), torch.full((1,), 0.5)
        expected = local.velocity(x, k, obs, ["pick"])
        other.close()
        time.sleep(0.3)
        torch.testing.assert_close(idle.velocity(x, k, obs, ["pick"]), expected)  # reconnected, same answer
        idle.close()
    finally:
        capped.stop()


def test_non_loopback_host_needs_allow_remote(local):
    with pytest.raises(ValueError, match=r"--host: expected a loopback address .* got '0.0.0.0'; pass --allow-remote"):
        ServerThread(local, host="0.0.0.0")
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("") and not is_loopback("example.org")


def test_allow_remote_without_token_warns(capsys):
    warn_if_exposed("0.0.0.0", None)
    assert "warning: serving on '0.0.0.0', reachable from other machines" in capsys.readouterr().err
    warn_if_exposed("127.0.0.1", None)
    assert capsys.readouterr().err == ""


@pytest.mark.parametrize("argv, words", [
    (["--port", "99999"], "--port: expected an integer in 0..65535 (0: any free port), got 99999"),
    (["--port", "-1"], "--port: expected an integer in 0..65535 (0: any free port), got -1"),
    (["--host", "0.0.0.0"], "--host: expected a loopback address"),
    (["--max-connections", "0"], "--max-connections: expected an integer >= 1, got 0"),
])
def test_serve_base_bad_arguments_are_one_line_errors_before_loading(argv, words, capsys, tmp_path):
    from ppsmm.cli import main

    # A base that does not exist: validation must refuse the arguments before anything is loaded.
    assert main(["serve-base", "--base", str(tmp_path / "missing"), *argv]) == 2
    err = capsys.readouterr().err
    assert words in err and err.count("\n") == 1, err
