"""Base chunk latency, local vs served: `python -m ppsmm.bases.latency --base CKPT [--chunks 30]`.

One chunk = what a policy pays per replan: one `encode` plus `denoising_steps` velocity calls (`BasePolicy.sample`).
The served base runs in a child process (as `ppsmm serve-base` would), so client and server do not share a GIL.
Both sides use one torch thread.
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import time
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

from ppsmm.bases.interface import BasePolicy
from ppsmm.specs import SensorSpec

WARMUP_CHUNKS = 3


def fake_obs(specs: dict[str, SensorSpec], batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Random observations `{key: (B, *spec.shape)}` of each spec's dtype."""
    rng = np.random.default_rng(seed)
    out = {}
    for key, spec in specs.items():
        shape = (batch, *spec.shape)
        if np.issubdtype(np.dtype(spec.dtype), np.integer):
            out[key] = rng.integers(0, 256, shape).astype(spec.dtype)
        else:
            out[key] = rng.standard_normal(shape).astype(spec.dtype)
    return out


def chunk_times_ms(base: BasePolicy, batch: int, chunks: int) -> np.ndarray:
    """Wall time in ms of `chunks` full base chunks at `batch` (after a short warm-up), shape `(chunks,)`."""
    obs, instruction = fake_obs(base.sensor_specs, batch), ["pick up the blue phone"] * batch
    noise = torch.randn(batch, base.action_spec.horizon, base.action_spec.dim, generator=torch.Generator().manual_seed(0))
    return time_calls_ms(lambda i: base.sample(obs, instruction, noise), chunks)


def time_calls_ms(call: Callable[[int], Any], count: int, warmup: int = WARMUP_CHUNKS) -> np.ndarray:
    """Wall time in ms of `call(i)` for i = warmup .. warmup + count - 1, after `warmup` untimed calls: `(count,)`."""
    times = []
    for i in range(warmup + count):
        start = time.perf_counter()
        call(i)
        times.append((time.perf_counter() - start) * 1e3)
    return np.array(times[warmup:])


def _serve_child(path: str, bf16: bool, ready: Connection) -> None:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    torch.set_num_threads(1)
    from ppsmm.bases.local import LocalBase
    from ppsmm.bases.server import BaseServer, ServerLimits, serve_forever
    from ppsmm.plugins import load_builtins

    load_builtins()
    base = LocalBase(path, bf16=bf16)
    serve_forever(BaseServer(base, ServerLimits.for_base(base)), "127.0.0.1", 0, on_ready=ready.send)


def start_server_process(path: Path, bf16: bool, timeout: float = 120.0) -> tuple[mp.Process, int]:
    """A `serve-base` equivalent in a child process on a free loopback port; returns (process, port)."""
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    process = ctx.Process(target=_serve_child, args=(str(path), bf16, child), daemon=True)
    process.start()
    if not parent.poll(timeout):
        process.kill()
        raise TimeoutError(f"base server process did not start within {timeout} s")
    return process, int(parent.recv())


def table(rows: list[tuple[int, str, np.ndarray]]) -> str:
    lines = ["| batch | base | p50 ms | p99 ms | mean ms | chunks |", "|---|---|---|---|---|---|"]
    for batch, where, ms in rows:
        lines.append(f"| {batch} | {where} | {np.percentile(ms, 50):.1f} | {np.percentile(ms, 99):.1f} | "
                     f"{ms.mean():.1f} | {len(ms)} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", type=Path, default=None, help="base checkpoint (default: the shipped base)")
    parser.add_argument("--chunks", type=int, default=30)
    parser.add_argument("--batches", default="1,100", help="comma-separated batch sizes")
    parser.add_argument("--bf16", action="store_true", help="bf16 autocast on both sides")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    from ppsmm.bases.local import LocalBase, default_base_path
    from ppsmm.bases.remote import RemoteBase
    from ppsmm.plugins import load_builtins

    load_builtins()
    path = args.base or default_base_path()
    local = LocalBase(path, bf16=args.bf16)
    process, port = start_server_process(path, args.bf16)
    rows = []
    try:
        with RemoteBase(f"ws://127.0.0.1:{port}", timeout=60.0) as served:
            for batch in (int(b) for b in args.batches.split(",")):
                rows.append((batch, "local", chunk_times_ms(local, batch, args.chunks)))
                rows.append((batch, "served", chunk_times_ms(served, batch, args.chunks)))
    finally:
        process.terminate()  # SIGTERM: the server shuts down gracefully
        process.join(10)
    steps = local.schedule.denoising_steps
    print(f"base {path} ({'bf16' if args.bf16 else 'fp32'}), one chunk = 1 encode + {steps} velocity calls")
    print(table(rows))
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    raise SystemExit(main())
