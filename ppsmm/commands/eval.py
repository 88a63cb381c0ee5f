"""`ppsmm eval --task T (--run RUN | --method base) --episodes N --seed-start S --out FILE.json [--gamma G]`."""
from __future__ import annotations

import argparse
import functools
from pathlib import Path

from ppsmm.bases import LocalBase
from ppsmm.cli import CommandError
from ppsmm.evaluation import EpisodeHooks, run_episodes, summarize, write_result
from ppsmm.methods import load_run
from ppsmm.overrides import parse_sets
from ppsmm.policies import BaseAlone
from ppsmm.registry import TASKS
from ppsmm.steering import DEFAULT_STEERING_STRENGTH, check_strength
from ppsmm.versioning import git_commit


def add_arguments(parser: argparse.ArgumentParser, name: str) -> None:
    parser.add_argument("--task", required=True, help="registered task name")
    who = parser.add_mutually_exclusive_group(required=True)
    who.add_argument("--run", type=Path, help="run directory written by `ppsmm train`")
    who.add_argument("--method", choices=["base"], help="evaluate the base alone")
    parser.add_argument("--base", type=Path, default=None, help="base checkpoint (default: the shipped base)")
    parser.add_argument("--episodes", type=int, required=True)
    parser.add_argument("--seed-start", type=int, default=1000, help="episode i uses seed S+i (every method)")
    parser.add_argument("--out", type=Path, required=True, help="result JSON; episodes stream to OUT.jsonl")
    parser.add_argument("--gamma", type=float, default=DEFAULT_STEERING_STRENGTH, help="steering strength (PPS)")
    parser.add_argument("--num-envs", type=int, default=4, help="environments stepped in lockstep")
    parser.add_argument("--perturb-at", type=int, default=None, help="apply the task's perturbation at this step")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="sets",
                        help="task option, e.g. --set num_phones=2")


def evaluate(task: str, policy, method: str, episodes: int, seed_start: int, out: Path, gamma: float,
             num_envs: int = 4, task_overrides: dict | None = None, perturb_at: int | None = None,
             on_frame=None) -> dict:
    """Run and write one evaluation (resuming from `out` + `.jsonl`); returns the result dict."""
    import tasks

    if episodes < 1:
        raise CommandError(f"--episodes must be >= 1, got {episodes}")
    seeds = list(range(seed_start, seed_start + episodes))
    make_env = functools.partial(tasks.make, task, **(task_overrides or {}))
    rows = run_episodes(make_env, policy, seeds, num_envs, out.with_suffix(".jsonl"),
                        EpisodeHooks(perturb_at=perturb_at, on_frame=on_frame), desc=f"{task}/{method}")
    result = summarize(rows, task=task, method=method, gamma=gamma, seed_start=seed_start,
                       task_overrides=task_overrides or {}, perturb_at=perturb_at, commit=git_commit())
    write_result(out, result)
    return result


def run(args: argparse.Namespace) -> int:
    TASKS.get(args.task)
    gamma = check_strength(args.gamma)
    base = LocalBase(args.base, bf16=True)
    overrides = parse_sets(args.sets)
    if args.run is not None:
        policy, info = load_run(args.run, base, gamma, task=args.task)
        method = info["method"]
    else:
        import tasks
        policy, method = BaseAlone(base, tasks.make(args.task, **overrides).instruction), "base"
    result = evaluate(args.task, policy, method, args.episodes, args.seed_start, args.out, gamma, args.num_envs,
                      overrides, args.perturb_at)
    lo, hi = result["ci95"]
    print(f"{args.task} {method} (gamma {gamma}): {result['successes']}/{result['episodes']} = "
          f"{100 * result['success_rate']:.0f}% [95% CI {100 * lo:.0f}-{100 * hi:.0f}%] -> {args.out}")
    return 0
