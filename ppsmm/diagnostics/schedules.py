"""Steering schedules on validation layouts: does steering only the high-noise steps keep the base's grasps?

A trained task proxy and reference (a PPS run's, or a stage-2 study's model folders) steer the base with every
schedule (`ppsmm.steering.STEERING_SCHEDULES`) at every gamma, closed loop on the validation seeds (from 3000:
disjoint from the demos and the evaluation seeds), resumable. Per row: successes, the outcomes, and on Phone the
lifts and the pick rate (right lifts / lifts), on Marble the episodes with a marble placed. The base alone is the
first row: a schedule is judged by what it keeps of the base's grasps ("no phone lifted") and what it adds.

    ppsmm study schedules --run runs/phone-pps --out runs/schedules \\
        --schedule constant --schedule interval:0.5,1 --schedule ramp:0.3,0.7 --gammas 0.4,1,2
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from ppsmm.checkpoint import read_json, write_json
from ppsmm.diagnostics.stage2 import VALIDATION_SEED_START, closed_loop
from ppsmm.methods.pps.policy import Steered
from ppsmm.policies import BaseAlone
from ppsmm.policy_io import load_policy
from ppsmm.steering import check_strength, parse_schedule


def _proxies(args: argparse.Namespace):
    if args.run is not None:
        return args.run / "task" / "model", args.run / "reference" / "model"
    if args.task_proxy is None or args.reference is None:
        raise ValueError("expected --run, or both --task-proxy and --reference (model folders)")
    return args.task_proxy, args.reference


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="phone", choices=("phone", "marble"), help="the proxies' task (default phone)")
    p.add_argument("--run", type=Path, default=None, help="a PPS run directory (its task proxy and reference)")
    p.add_argument("--task-proxy", type=Path, default=None, help="a task-proxy model folder (instead of --run)")
    p.add_argument("--reference", type=Path, default=None, help="a reference-proxy model folder (instead of --run)")
    p.add_argument("--schedule", dest="schedules", action="append", default=[], metavar="SPEC",
                   help="a steering schedule, repeatable (default: constant, interval:0.5,1, ramp:0.3,0.7)")
    p.add_argument("--gammas", default="0.4,1", help="steering strengths, comma-separated (default 0.4,1)")
    p.add_argument("--episodes", type=int, default=100, help="closed-loop episodes per row (default 100)")
    p.add_argument("--seed-start", type=int, default=VALIDATION_SEED_START,
                   help=f"first seed (default {VALIDATION_SEED_START}, the validation layouts)")
    p.add_argument("--base", default=None, help="base: checkpoint folder or ws://HOST:PORT (default: shipped)")
    p.add_argument("--out", type=Path, required=True, help="folder for the episode logs and results.json")
    args = p.parse_args(argv)
    schedules = args.schedules or ["constant", "interval:0.5,1", "ramp:0.3,0.7"]
    for spec in schedules:
        parse_schedule(spec)
    gammas = [check_strength(float(g)) for g in args.gammas.split(",") if g]
    task_dir, reference_dir = _proxies(args)
    torch.set_num_threads(1)
    from ppsmm.bases import make_base

    base = make_base(args.base)
    task_proxy, reference = load_policy(task_dir)[0], load_policy(reference_dir)[0]
    instruction = read_json(args.run / "run.json")["instruction"] if args.run else _instruction(args.task)
    seeds = range(args.seed_start, args.seed_start + args.episodes)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "results.json"
    results = json.loads(path.read_text()) if path.exists() else {}
    key = {"study": "schedules", "task": args.task, "task_proxy": str(task_dir), "reference": str(reference_dir),
           "base": base.fingerprint(), "seed_start": args.seed_start}
    rows = {"base": BaseAlone(base, instruction)}
    rows.update({f"{spec}@{g:g}": Steered(base, instruction, task_proxy, reference, g, schedule=spec)
                 for spec in schedules for g in gammas})
    for name, policy in rows.items():
        if name not in results:
            log = args.out / f"{name.replace(':', '_').replace(',', '-')}.jsonl"
            results[name] = closed_loop(policy, log, {**key, "row": name}, seeds, task=args.task)
            write_json(path, results)
        print(name, json.dumps(results[name]), flush=True)


def _instruction(task: str) -> str:
    from ppsmm.envs import make_task

    return make_task(task).instruction


if __name__ == "__main__":
    main()
