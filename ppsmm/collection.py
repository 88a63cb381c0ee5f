"""Scripted-expert demonstrations for a task, written as a LeRobotDataset (the library behind `ppsmm collect`).

By default only successful episodes are kept (PPS trains on successful demos, paper Sec. 4): seeds S, S+1, ... are
tried in order until N episodes succeed, up to `max_attempts`. With `only_success=False`, exactly the seeds
S..S+N-1 are stored, each with its success flag. Every argument is checked before the simulator is built or a file
is written.
"""
from __future__ import annotations

import sys
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

from ppsmm.data import Episode, check_replaceable, clean_staging, write_dataset
from ppsmm.overrides import apply
from ppsmm.registry import TASKS

EXPERT_STREAM = 0xE1
"""salt of the expert's random stream, so it is seeded by the episode seed but independent of the layout."""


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


def check_counts(episodes: Any, seed: Any, max_attempts: Any) -> None:
    """Raise ValueError naming the option when a count or seed is not a usable integer."""
    for option, value, low in (("--episodes", episodes, 1), ("--seed", seed, 0)):
        if not _is_int(value) or value < low:
            raise ValueError(f"{option} must be an integer >= {low}, got {value!r}")
    if max_attempts is not None and (not _is_int(max_attempts) or max_attempts < episodes):
        raise ValueError(f"--max-attempts must be an integer >= --episodes ({episodes}), got {max_attempts!r}")


def _is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def task_config(config: Any, overrides: Mapping[str, Any]) -> Any:
    """`config` (a task's frozen Config) with every `--set key=value` applied; a key the config lacks or a value
    of the wrong type raises ValueError naming `--set key`, the expected type and the value."""
    for key, value in overrides.items():
        config = apply(config, key, value)
    hints = typing.get_type_hints(type(config))
    for key in overrides:
        if "." not in key:
            _check_type(value=getattr(config, key), hint=hints.get(key, Any), option=f"--set {key}")
    return config


def _check_type(value: Any, hint: Any, option: str) -> None:
    """`apply` compares a value with the default's type; this also covers fields whose default is None."""
    union = isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union
    members = typing.get_args(hint) if union else (hint,)
    if not all(isinstance(t, type) for t in members):
        return  # a generic alias or Any: the comparison with the default is all there is
    if not any(_is_instance(value, t) for t in members):
        names = " or ".join("null" if t is type(None) else t.__name__ for t in members)
        raise ValueError(f"{option}: expected {names}, got {value!r}")


def _is_instance(value: Any, kind: type) -> bool:
    if kind is int:
        return _is_int(value)
    if kind is float:
        return _is_int(value) or isinstance(value, float)
    return isinstance(value, kind)


def collect(task_name: str, episodes: int, out: Path, seed: int = 0, overrides: dict[str, Any] | None = None,
            only_success: bool = True, max_attempts: int | None = None, overwrite: bool = False,
            progress: bool = True, command: str = "") -> Tally:
    """Build the task, run its expert and write the dataset at `out`. Returns the tally of every attempt.

    Raises (before any simulation or file): ValueError for a bad count, seed or task override; RegistryError for
    an unknown task; FileExistsError when `out` exists and may not be replaced (see `data.check_replaceable`).
    """
    check_counts(episodes, seed, max_attempts)
    max_attempts = (3 * episodes if only_success else episodes) if max_attempts is None else max_attempts
    cls, overrides = TASKS.get(task_name), dict(overrides or {})
    config = task_config(cls.Config(), overrides)
    check_out(Path(out), overwrite)  # fail before minutes of simulation, not after
    task = cls(config)
    try:
        return _write(task, task_name, episodes, Path(out), seed, overrides, only_success, max_attempts, overwrite,
                      progress, command)
    finally:
        getattr(task, "close", lambda: None)()  # frees the offscreen renderer


def check_out(out: Path, overwrite: bool) -> None:
    """Raise FileExistsError unless a dataset may be written at `out` (absent, or replaceable with `overwrite`)."""
    clean_staging(out)  # first: it may give back a dataset a killed run had finished
    if out.exists():
        if not overwrite:
            raise FileExistsError(f"dataset directory {out} already exists; pass --overwrite to replace it")
        check_replaceable(out)


def _write(task: Any, task_name: str, episodes: int, out: Path, seed: int, overrides: dict[str, Any],
           only_success: bool, max_attempts: int, overwrite: bool, progress: bool, command: str) -> Tally:
    tally = Tally()
    # write_dataset merges `meta` into the sidecar after the last episode, so the tally entries are final.
    meta: dict[str, Any] = {"task": task_name, "task_overrides": overrides, "collect_command": command,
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
    return tally


def _with_tally(stream: Iterator[Episode], tally: Tally, meta: dict[str, Any]) -> Iterator[Episode]:
    yield from stream
    meta.update(attempted_seeds=tally.seeds, attempt_success=tally.successes,
                expert_success_rate=tally.success_rate)
