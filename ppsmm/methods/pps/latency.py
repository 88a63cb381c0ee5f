"""Chunk latency of the steered policy against the base alone, in one process on the same observations:
`python -m ppsmm.methods.pps.latency --run RUN [--base CKPT] [--chunks 20] [--steering-schedule interval:0.5,1]`.

One chunk = what a policy pays per replan: the observation encodings plus 10 denoising steps.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from ppsmm.bases import make_base
from ppsmm.measure import time_policies
from ppsmm.data import load_dataset
from ppsmm.methods.common import load_run
from ppsmm.methods.pps.policy import Steered
from ppsmm.policies import BaseAlone


def measure(run: Path, base_path: Path | None, chunks: int, batches: tuple[int, ...] = (1, 100),
            schedule: str = "constant") -> dict:
    """`{batch_B: {policy: {p50_ms, p99_ms}, "ratio_p50 <policy>": x}}`; a schedule that switches steering off at
    some steps skips the proxies' calls there (`ppsmm.steering.steer_pair`), so it is part of the cost."""
    base = make_base(base_path)
    steered, info = load_run(run, base, gamma=0.4, steering_schedule=schedule)
    data = load_dataset(Path(info["data"]))
    alone = BaseAlone(base, info["instruction"])
    policies = {"base": alone, info["method"]: steered}
    if isinstance(steered, Steered) and steered.reference is not None:  # the same proxies, called one after the other
        policies[f"{info['method']} (two calls)"] = Steered(base, info["instruction"], steered.task_proxy,
                                                            steered.reference, steered.gamma, paired=False,
                                                            schedule=schedule)
    timed = time_policies(policies, data, batches, chunks)
    out = {}
    for batch in batches:
        key = f"batch_{batch}"
        row = {name: timed[name][key] for name in policies}
        for name in list(policies)[1:]:
            row[f"ratio_p50 {name}"] = row[name]["p50_ms"] / row["base"]["p50_ms"]
        out[key] = row
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", type=Path, required=True)
    parser.add_argument("--base", default=None, help="base: checkpoint folder or ws://HOST:PORT")
    parser.add_argument("--chunks", type=int, default=20)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--steering-schedule", default="constant", help="gamma over denoising time (ppsmm.steering)")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    print(json.dumps(measure(args.run, args.base, args.chunks, schedule=args.steering_schedule), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
