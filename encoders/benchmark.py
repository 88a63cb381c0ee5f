"""CPU cost of every registered encoder: `python -m encoders.benchmark [--batch 64] [--threads 2]`.

Prints, per encoder (and a few option variants), the parameter count and the best-of-N wall time of a forward pass
and of forward + backward at the given batch size, on the team's default input shapes (docs/design.md section 3).
Best-of-N rather than the median (as `timeit` advises): on the shared 2-core VMs the median of the same row moved
by up to 10x between runs while other jobs ran; rerun on an idle machine for numbers to quote.
"""
from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # 2-core machines stall in OpenBLAS otherwise (docs/design.md 2)

import torch  # noqa: E402

import encoders  # noqa: E402,F401  (registers the built-ins)
from ppsmm.registry import ENCODERS  # noqa: E402

# Extra rows beyond each encoder's defaults: (label, encoder name, input shape or None, options).
VARIANTS = (
    ("rgb tokens", "rgb", None, {"tokens": True}),
    ("rgb 128px", "rgb", (128, 128, 3), {}),
    ("pointcloud xyzrgb", "pointcloud", (512, 6), {}),
    ("audio no-ild", "audio", None, {"ild": False}),
)


def best_ms(fn: Callable[[], object], repeats: int, warmup: int = 2) -> float:
    """Shortest wall time of `fn()` over `repeats` calls in milliseconds, after `warmup` untimed calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return 1000.0 * min(times)


def bench_tensor_encoder(name: str, shape: tuple[int, ...] | None, kwargs: dict, batch: int,
                         repeats: int, out_dim: int) -> tuple[int, float, float]:
    """(parameters, forward ms, forward+backward ms) of one encoder at batch size `batch`."""
    cls = ENCODERS.get(name)
    enc = cls(shape or cls.example_input_shape(), out_dim=out_dim, **kwargs)
    x = enc.fake_input(batch)

    def forward() -> None:
        with torch.no_grad():
            enc(x)

    def forward_backward() -> None:
        enc.zero_grad(set_to_none=True)
        enc(x).square().mean().backward()

    params = sum(p.numel() for p in enc.parameters())
    return params, best_ms(forward, repeats), best_ms(forward_backward, repeats)


def bench_text(batch: int, repeats: int) -> list[str]:
    """Rows for the text encoder: first-use load, per-new-instruction embedding, cached forward."""
    from encoders.text import TextEncoder, load_minilm

    start = time.perf_counter()
    load_minilm()
    load_s = time.perf_counter() - start
    enc = TextEncoder()
    texts = [f"pick up object number {i}" for i in range(batch)]
    start = time.perf_counter()
    enc(texts)
    per_new_ms = 1000.0 * (time.perf_counter() - start) / batch
    cached_ms = best_ms(lambda: enc(texts), repeats)
    return [f"{'text (MiniLM, frozen)':<22} {0:>10,} {cached_ms:>10.2f} {'-':>12}   cached forward",
            f"{'':<22} {'':>10} {per_new_ms:>10.2f} {'-':>12}   per new instruction (ms); model load {load_s:.1f} s"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out-dim", type=int, default=128)
    parser.add_argument("--skip-text", action="store_true", help="do not load the MiniLM (about 5 s)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(f"batch {args.batch}, {torch.get_num_threads()} threads, torch {torch.__version__}, out_dim {args.out_dim}, "
          f"best of {args.repeats}")
    print(f"{'encoder':<22} {'params':>10} {'fwd ms':>10} {'fwd+bwd ms':>12}   input (per sample)")
    rows = [(n, n, None, {}) for n in ENCODERS.names() if n != "text"] + list(VARIANTS)
    for label, name, shape, kwargs in rows:
        params, fwd, fwd_bwd = bench_tensor_encoder(name, shape, kwargs, args.batch, args.repeats, args.out_dim)
        shape = shape or ENCODERS.get(name).example_input_shape()
        print(f"{label:<22} {params:>10,} {fwd:>10.2f} {fwd_bwd:>12.2f}   {shape}")
    if not args.skip_text and "text" in ENCODERS:
        print("\n".join(bench_text(args.batch, args.repeats)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
