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
from ppsmm.policies import BaseAlone, Steered
from ppsmm.report.frames import EpisodeVideos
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
    parser.add_argument("--videos", type=int, default=0, metavar="K",
                        help="save mp4s of the first K episodes with every sensor stream (OUT-seed<S>.mp4)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="sets",
                        help="task option, e.g. --set num_phones=2")


def evaluate(task: str, policy, method: str, episodes: int, seed_start: int, out: Path, gamma: float,
             num_envs: int = 4, task_overrides: dict | None = None, perturb_at: int | None = None,
             on_frame=None) -> dict:
    """Run and write one evaluation (resuming from `out` + `.jsonl`); returns the result dict."""
    import tasks
    from tasks.vector import VectorTask

    if episodes < 1:
        raise CommandError(f"--episodes must be >= 1, got {episodes}")
    seeds = list(range(seed_start, seed_start + episodes))
    hooks = EpisodeHooks(perturb_at=perturb_at, on_frame=on_frame)
    jsonl = out.with_suffix(".jsonl")
    if num_envs > 1:  # subprocess environments: physics and rendering of E envs run in parallel
        with VectorTask(task, task_overrides or {}, min(num_envs, episodes)) as pool:
            rows = run_episodes(pool, policy, seeds, pool.num_envs, jsonl, hooks, desc=f"{task}/{method}")
    else:
        make_env = functools.partial(tasks.make, task, **(task_overrides or {}))
        rows = run_episodes(make_env, policy, seeds, 1, jsonl, hooks, desc=f"{task}/{method}")
    result = summarize(rows, task=task, method=method, gamma=gamma, seed_start=seed_start,
                       task_overrides=task_overrides or {}, perturb_at=perturb_at, commit=git_commit())
    write_result(out, result)
    return result


def _forget(jsonl: Path, seeds: set[int]) -> None:
    """Drop the rows of `seeds` from a resumable episode log (atomically), so those episodes run again."""
    if not jsonl.exists():
        return
    import json

    from ppsmm.checkpoint import atomic_write_bytes

    kept = []
    for line in jsonl.read_text().splitlines():
        try:
            if json.loads(line)["seed"] in seeds:
                continue
        except (json.JSONDecodeError, KeyError, TypeError):
            continue
        kept.append(line)
    atomic_write_bytes(jsonl, ("\n".join(kept) + "\n" if kept else "").encode())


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
    if args.videos < 0:
        raise CommandError(f"--videos must be >= 0, got {args.videos}")
    videos = EpisodeVideos(range(args.seed_start, args.seed_start + min(args.videos, args.episodes)))
    if args.videos:  # recorded episodes must actually run, so they are not resumed from the JSONL
        _forget(args.out.with_suffix(".jsonl"), set(videos.frames))
    result = evaluate(args.task, policy, method, args.episodes, args.seed_start, args.out, gamma, args.num_envs,
                      overrides, args.perturb_at, on_frame=videos if args.videos else None)
    for path in videos.write(lambda seed: args.out.with_name(f"{args.out.stem}-seed{seed}.mp4")):
        print(f"video: {path}")
    lo, hi = result["ci95"]
    steered = f" (gamma {gamma})" if isinstance(policy, Steered) else ""  # only steering reads gamma
    print(f"{args.task} {method}{steered}: {result['successes']}/{result['episodes']} = "
          f"{100 * result['success_rate']:.0f}% [95% CI {100 * lo:.0f}-{100 * hi:.0f}%] -> {args.out}")
    return 0
