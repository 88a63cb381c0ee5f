"""Chunk latency of the steered policy against the base alone, in one process on the same observations:
`python -m ppsmm.pps.latency --run RUN [--base CKPT] [--chunks 20]`.

One chunk = what a policy pays per replan: the observation encodings plus 10 denoising steps.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from ppsmm.bases import LocalBase
from ppsmm.data import load_dataset
from ppsmm.methods import load_run
from ppsmm.policies import BaseAlone, ChunkPolicy, Steered


def chunk_ms(policy: ChunkPolicy, obs: dict[str, np.ndarray], chunks: int, warmup: int = 3) -> np.ndarray:
    """Wall time in ms of `chunks` calls of `policy.act` `(chunks,)`, after `warmup` untimed calls."""
    batch = next(iter(obs.values())).shape[0]
    spec = policy.action_spec
    times = []
    for i in range(warmup + chunks):
        noise = torch.randn(batch, spec.horizon, spec.dim, generator=torch.Generator().manual_seed(i))
        start = time.perf_counter()
        policy.act(obs, noise)
        if i >= warmup:
            times.append(1000 * (time.perf_counter() - start))
    return np.array(times)


def measure(run: Path, base_path: Path | None, chunks: int, batches: tuple[int, ...] = (1, 100)) -> dict:
    base = LocalBase(base_path, bf16=True)
    steered, info = load_run(run, base, gamma=0.4)
    data = load_dataset(Path(info["data"]))
    alone = BaseAlone(base, info["instruction"])
    policies = {"base": alone, info["method"]: steered}
    if isinstance(steered, Steered) and steered.reference is not None:  # the same proxies, called one after the other
        policies[f"{info['method']} (two calls)"] = Steered(base, info["instruction"], steered.task_proxy,
                                                            steered.reference, steered.gamma, paired=False)
    timed = time_policies(policies, data, batches, chunks)
    out = {}
    for batch in batches:
        key = f"batch_{batch}"
        row = {name: timed[name][key] for name in policies}
        for name in list(policies)[1:]:
            row[f"ratio_p50 {name}"] = row[name]["p50_ms"] / row["base"]["p50_ms"]
        out[key] = row
    return out


def time_policies(policies: dict[str, ChunkPolicy], data, batches: tuple[int, ...], chunks: int) -> dict:
    """p50/p99 chunk latency (ms) `{name: {"batch_B": {p50_ms, p99_ms}}}` of each policy on the same demo
    observations, all policies timed at one batch size before the next, so they see the same machine load."""
    out: dict[str, dict] = {name: {} for name in policies}
    for batch in batches:
        obs = data.observation(np.arange(batch) % data.num_frames)
        for name, policy in policies.items():
            t = chunk_ms(policy, obs, chunks)
            out[name][f"batch_{batch}"] = {"p50_ms": float(np.percentile(t, 50)), "p99_ms": float(np.percentile(t, 99))}
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True)
    parser.add_argument("--base", type=Path, default=None)
    parser.add_argument("--chunks", type=int, default=20)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(json.dumps(measure(args.run, args.base, args.chunks), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
