"""Evaluation throughput: episodes per second of one method, and where an evaluation's time goes.

    python -m ppsmm.benchmarks.eval_throughput --task marble --run RUN [--episodes 20] [--num-envs 1,4,16]

For each pool width it runs the same seeds (from 9000, outside the validation and evaluation ranges) twice, once
with the base alone and once with the run's steered policy, through `ppsmm.evaluation.run_episodes` (the bench's own
loop), and prints the episodes per second, the share of the wall time spent inside the policy's `act` (the
network) and the rest (environments: physics, rendering, sensors; and the pool's messages). Each episode depends
only on its seed and the policy, not on the pool's width, so the printed successes must be equal across widths
(the benchmark says so when they are not).

A benchmark, not a test: the numbers depend on the machine and on what else runs on it.
"""
from __future__ import annotations

import argparse
import json
import time
from typing import Any, Sequence

import numpy as np
import torch

from ppsmm.bases import make_base
from ppsmm.evaluation import episodes_of
from ppsmm.methods import load_run
from ppsmm.policies import BaseAlone, ChunkPolicy

SEED_START = 9000  # outside the validation (3000-) and evaluation (1000-) seeds: a benchmark never measures them


class TimedPolicy:
    """A ChunkPolicy that adds the wall time of every `act` call to `seconds` (and counts the calls)."""

    def __init__(self, policy: ChunkPolicy):
        self.policy, self.seconds, self.calls = policy, 0.0, 0

    def __getattr__(self, name: str) -> Any:
        return getattr(self.policy, name)

    def act(self, obs: dict[str, np.ndarray], noise: torch.Tensor) -> np.ndarray:
        start = time.perf_counter()
        out = self.policy.act(obs, noise)
        self.seconds += time.perf_counter() - start
        self.calls += 1
        return out


def measure(task: str, policy: ChunkPolicy, episodes: int, num_envs: int,
            task_overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """One evaluation of `episodes` seeds on `num_envs` environments: its throughput and where its time went."""
    timed = TimedPolicy(policy)
    seeds = list(range(SEED_START, SEED_START + episodes))
    start = time.perf_counter()
    rows = episodes_of(task, timed, seeds, num_envs, dict(task_overrides or {}))
    wall = time.perf_counter() - start
    return {"num_envs": num_envs, "episodes": episodes, "successes": sum(bool(r["success"]) for r in rows),
            "steps": sum(r["steps"] for r in rows), "seconds": round(wall, 2),
            "episodes_per_s": round(episodes / wall, 3), "policy_share": round(timed.seconds / wall, 3),
            "policy_calls": timed.calls, "ms_per_policy_call": round(1e3 * timed.seconds / max(timed.calls, 1), 1)}


def table(rows: Sequence[dict[str, Any]]) -> str:
    head = "| method | envs | episodes/s | policy share | ms per policy call | calls | successes |"
    lines = [head, "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['method']} | {r['num_envs']} | {r['episodes_per_s']:.3f} | {r['policy_share']:.0%} | "
                     f"{r['ms_per_policy_call']} | {r['policy_calls']} | {r['successes']}/{r['episodes']} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", required=True)
    parser.add_argument("--run", required=True, help="a run folder written by `ppsmm train` (its method is timed)")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--num-envs", default="1,4,16", help="comma-separated pool widths")
    parser.add_argument("--gamma", type=float, default=2.0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", help="also write the rows to this JSON file")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    from ppsmm.envs import make_task

    base = make_base(None, "fp32", torch.device("cpu"))
    steered, info = load_run(args.run, base, args.gamma, task=args.task)
    policies = {"base": BaseAlone(base, make_task(args.task).instruction), info["method"]: steered}
    rows = []
    for width in [int(w) for w in args.num_envs.split(",")]:
        for method, policy in policies.items():
            rows.append({"method": method, **measure(args.task, policy, args.episodes, width)})
            print(json.dumps(rows[-1]), flush=True)
    for method in policies:
        wins = {r["successes"] for r in rows if r["method"] == method}
        if len(wins) > 1:
            print(f"warning: {method}: successes differ across pool widths {sorted(wins)}")
    print(table(rows))
    if args.json:
        from ppsmm.checkpoint import write_json
        write_json(args.json, {"task": args.task, "run": args.run, "gamma": args.gamma, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
