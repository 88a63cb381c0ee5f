"""`ppsmm collect`: run a task's scripted expert and write the demos as a LeRobotDataset (DESIGN.md sec. 4).

By default only successful episodes are kept (PPS trains on successful demos, paper Sec. 4): seeds S, S+1, ... are
tried in order until N episodes succeed, up to `--max-attempts`. With `--keep-failures`, exactly the seeds
S..S+N-1 are stored, each with its success flag. The expert success rate over all attempts is printed.
"""
from __future__ import annotations

import argparse
import shlex
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from ppsmm.overrides import parse_sets
from ppsmm.data import Episode, write_dataset

EXPERT_STREAM = 0xE1
"""salt of the expert's random stream, so it is seeded by the episode seed but independent of the layout."""


def add_arguments(parser: argparse.ArgumentParser, name: str) -> None:
    parser.add_argument("--task", required=True, help="registered task name (see `ppsmm tasks`)")
    parser.add_argument("--episodes", required=True, type=int, metavar="N", help="episodes to store")
    parser.add_argument("--out", required=True, type=Path, metavar="DIR", help="dataset directory to create")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="first seed; episode i uses S+i")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                        help="task option, value parsed as JSON when possible (e.g. --set num_marbles=2)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
    parser.add_argument("--keep-failures", action="store_true",
                        help="store seeds S..S+N-1 whatever their outcome (default: only successes)")
    parser.add_argument("--max-attempts", type=int, default=None, metavar="M",
                        help="give up after M seeds when collecting successes (default 3N)")


@dataclass
class Tally:
    """What the expert did so far: the seeds tried and which succeeded."""

    seeds: list[int] = field(default_factory=list)
    successes: list[bool] = field(default_factory=list)

    @property
    def success_rate(self) -> float:
        return float(np.mean(self.successes)) if self.successes else 0.0

    def line(self) -> str:
        n = len(self.successes)
        return f"expert success rate: {sum(self.successes)}/{n} = {100 * self.success_rate:.1f}%"


def rollout_expert(task: Any, seed: int) -> Episode:
    """One episode of the scripted expert from the initial state `seed` fully determines."""
    obs, info = task.reset(seed=seed)
    expert = task.expert(np.random.default_rng([EXPERT_STREAM, seed]))
    keys, dim = list(task.sensor_specs), task.action_spec.dim
    observations, actions = [], []
    success, tail = False, getattr(task, "demo_tail_steps", 0)
    for _ in range(task.max_steps):
        action = np.asarray(expert.act(task), dtype=np.float32)
        if action.shape != (dim,):
            raise ValueError(f"expert action must have shape ({dim},), got {action.shape}")
        observations.append({k: np.array(obs[k]) for k in keys})  # copy: a task may reuse its buffers
        actions.append(action)
        obs, _, terminated, truncated, info = task.step(action)
        if success:  # recording the task's tail after the success step
            tail -= 1
            if tail <= 0:
                break
        elif terminated or truncated:
            success = bool(info.get("success", False))
            if not success or tail <= 0:
                break
    return Episode(observations, np.stack(actions), success, str(task.instruction), seed)


def expert_episodes(task: Any, episodes: int, seed: int, only_success: bool, max_attempts: int,
                    tally: Tally, progress: bool = True) -> Iterator[Episode]:
    """Yield `episodes` expert episodes (only successes if asked), recording every attempt in `tally`."""
    from tqdm import tqdm

    bar = tqdm(total=episodes, unit="ep", desc="collect", disable=not progress, file=sys.stderr)
    kept = 0
    try:
        for attempt_seed in range(seed, seed + max_attempts):
            if kept == episodes:
                return
            episode = rollout_expert(task, attempt_seed)
            tally.seeds.append(attempt_seed)
            tally.successes.append(episode.success)
            bar.set_postfix(success=f"{100 * tally.success_rate:.0f}%")
            if episode.success or not only_success:
                kept += 1
                bar.update()
                yield episode
    finally:
        bar.close()


def collect(task_name: str, episodes: int, out: Path, seed: int = 0, overrides: dict[str, Any] | None = None,
            only_success: bool = True, max_attempts: int | None = None, overwrite: bool = False,
            progress: bool = True, command: str = "") -> Tally:
    """Build the task, run its expert and write the dataset at `out`. Returns the tally of every attempt."""
    if episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {episodes}")
    max_attempts = (3 * episodes if only_success else episodes) if max_attempts is None else max_attempts
    if max_attempts < episodes:
        raise ValueError(f"--max-attempts must be >= --episodes ({episodes}), got {max_attempts}")
    if out.exists() and not overwrite:  # fail before minutes of simulation, not after
        raise FileExistsError(f"dataset directory {out} already exists; pass --overwrite to replace it")
    import tasks  # mujoco: only this command needs the simulator

    task = tasks.make(task_name, **(overrides or {}))
    tally = Tally()
    # write_dataset merges `meta` into the sidecar after the last episode, so the tally entries are final.
    meta: dict[str, Any] = {"task": task_name, "task_overrides": overrides or {}, "collect_command": command,
                            "only_success": only_success, "requested_episodes": episodes}
    stream = expert_episodes(task, episodes, seed, only_success, max_attempts, tally, progress)
    try:
        write_dataset(out, f"ppsmm/{task_name}", int(round(task.action_spec.control_hz)), task.sensor_specs,
                      task.action_spec.dim, _with_tally(stream, tally, meta), overwrite=overwrite, meta=meta)
    except ValueError as err:
        if tally.seeds and not any(tally.successes) and only_success:
            raise ValueError(f"no successful expert episode in {len(tally.seeds)} attempts "
                             f"(seeds {tally.seeds[0]}..{tally.seeds[-1]}); nothing written") from err
        raise
    finally:
        getattr(task, "close", lambda: None)()  # frees the offscreen renderer
    return tally


def _with_tally(stream: Iterator[Episode], tally: Tally, meta: dict[str, Any]) -> Iterator[Episode]:
    yield from stream
    meta.update(attempted_seeds=tally.seeds, attempt_success=tally.successes,
                expert_success_rate=tally.success_rate)


def command_line(args: argparse.Namespace) -> str:
    """The canonical command that reproduces this dataset (stored in its sidecar)."""
    parts = ["ppsmm", "collect", "--task", args.task, "--episodes", str(args.episodes), "--out", str(args.out),
             "--seed", str(args.seed)]
    for item in args.overrides:
        parts += ["--set", item]
    if args.keep_failures:
        parts.append("--keep-failures")
    if args.max_attempts is not None:
        parts += ["--max-attempts", str(args.max_attempts)]
    return shlex.join(parts)


def run(args: argparse.Namespace) -> int:
    tally = collect(args.task, args.episodes, args.out, args.seed, parse_sets(args.overrides),
                    only_success=not args.keep_failures, max_attempts=args.max_attempts,
                    overwrite=args.overwrite, command=command_line(args))
    stored = len(tally.seeds) if args.keep_failures else sum(tally.successes)
    print(f"{tally.line()} (seeds {tally.seeds[0]}..{tally.seeds[-1]})")
    print(f"wrote {stored} episodes to {args.out}")
    if stored < args.episodes:
        print(f"warning: only {stored} of {args.episodes} episodes succeeded within {len(tally.seeds)} attempts; "
              "raise --max-attempts or check the expert", file=sys.stderr)
        return 1
    return 0
