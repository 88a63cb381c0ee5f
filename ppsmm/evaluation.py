"""Closed-loop evaluation: episode i uses seed `seed_start + i` for every method (identical initial states and
identical initial noise), chunks of H actions of which the first `execute_steps` run, results streamed to JSONL
so a killed evaluation resumes where it stopped."""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from tqdm import tqdm

from ppsmm.checkpoint import write_json
from ppsmm.policies import ChunkPolicy


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score 95% interval for a binomial proportion (well behaved at 0% and 100%)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def chunk_noise(seed: int, chunk: int, horizon: int, dim: int) -> torch.Tensor:
    """The initial noise of chunk `chunk` of the episode with `seed`: the same for every method."""
    g = torch.Generator().manual_seed(seed * 10_007 + chunk)
    return torch.randn(horizon, dim, generator=g)


@dataclass
class EpisodeHooks:
    """Optional per-step hooks: `perturb_at` step index (robustness runs), `on_frame(env_index, obs)` (videos)."""

    perturb_at: int | None = None
    on_frame: Callable[[int, int, dict], None] | None = None


def _read_done(jsonl: Path | None) -> dict[int, dict]:
    if jsonl is None or not jsonl.exists():
        return {}
    done = {}
    for line in jsonl.read_text().splitlines():
        if line.strip():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue  # a line cut by a kill: that episode is rerun
            done[int(row["seed"])] = row
    return done


class InlinePool:
    """E environments in this process, driven like `tasks.vector.VectorTask` (`submit(i, command, arg)`, then
    `result(i)`), for tests and for callers that already hold an env factory."""

    def __init__(self, make_env: Callable[[], Any], num_envs: int):
        self.envs = [make_env() for _ in range(num_envs)]
        self.num_envs, self._pending = num_envs, {}

    def submit(self, index: int, command: str, arg: Any = None) -> None:
        env = self.envs[index]
        if command == "reset":
            self._pending[index] = env.reset(seed=arg)
        elif command == "step":
            self._pending[index] = env.step(arg)
        elif command == "perturb":
            self._pending[index] = env.perturb()
        else:
            raise ValueError(f"unknown env command {command!r}; expected reset, step or perturb")

    def result(self, index: int) -> Any:
        return self._pending.pop(index)

    def close(self) -> None:
        for env in self.envs:
            env.close()


def run_episodes(envs: Callable[[], Any] | Any, policy: ChunkPolicy, seeds: Sequence[int], num_envs: int = 1,
                 jsonl: Path | None = None, hooks: EpisodeHooks = EpisodeHooks(), desc: str = "eval") -> list[dict]:
    """Run one episode per seed on `num_envs` environments in lockstep: the policy is queried once for the batch of
    running episodes, then every environment steps its chunk (subprocess environments step in parallel).

    `envs` is an env factory (environments built here, in this process) or a pool with `submit/result/close` and
    `num_envs` (`tasks.vector.VectorTask`). Returns rows `{seed, success, steps, outcome}` in seed order (outcome: the task's label of how the episode
    ended); rows already in
    `jsonl` are not rerun. Each episode depends only on its seed and the policy, not on the pool or its width.
    """
    done = _read_done(jsonl)
    todo = [s for s in seeds if s not in done]
    sink = _open_sink(jsonl)
    pool = InlinePool(envs, min(num_envs, len(todo))) if callable(envs) else envs
    bar = tqdm(total=len(seeds), initial=len(seeds) - len(todo), desc=desc, dynamic_ncols=True, leave=False)
    try:
        slots: list[dict | None] = [None] * pool.num_envs
        queue = list(todo)
        while True:
            _reset_free(pool, slots, queue)
            active = [i for i, s in enumerate(slots) if s is not None]
            if not active:
                break
            chunks = _act(policy, [slots[i] for i in active])
            finished = _execute(pool, slots, dict(zip(active, chunks)), policy.action_spec.execute_steps, hooks)
            for i in finished:
                result = {k: slots[i][k] for k in ("seed", "success", "steps", "outcome")}
                done[result["seed"]] = result
                if sink is not None:
                    sink.write(json.dumps(result) + "\n")
                    sink.flush()
                bar.update(1)
                slots[i] = None
    finally:
        bar.close()
        if callable(envs):
            pool.close()
        if sink is not None:
            sink.close()
    return [done[s] for s in seeds]


def _open_sink(jsonl: Path | None):
    if jsonl is None:
        return None
    jsonl.parent.mkdir(parents=True, exist_ok=True)
    if jsonl.exists() and jsonl.stat().st_size and not jsonl.read_bytes().endswith(b"\n"):
        with jsonl.open("a") as f:  # a line cut by a kill: close it so new rows start on their own line
            f.write("\n")
    return jsonl.open("a")


def _reset_free(pool, slots: list[dict | None], queue: list[int]) -> None:
    fresh = []
    for i in range(len(slots)):
        if slots[i] is None and queue:
            seed = queue.pop(0)
            slots[i] = {"seed": seed, "obs": None, "steps": 0, "chunk": 0, "success": False, "outcome": None}
            pool.submit(i, "reset", seed)
            fresh.append(i)
    for i in fresh:
        slots[i]["obs"] = pool.result(i)[0]


def _act(policy: ChunkPolicy, slots: list[dict]) -> np.ndarray:
    spec = policy.action_spec
    obs = {k: np.stack([s["obs"][k] for s in slots]) for k in slots[0]["obs"]}
    noise = torch.stack([chunk_noise(s["seed"], s["chunk"], spec.horizon, spec.dim) for s in slots])
    for s in slots:
        s["chunk"] += 1
    return policy.act(obs, noise)


def _execute(pool, slots: list[dict | None], chunks: dict[int, np.ndarray], execute_steps: int,
             hooks: EpisodeHooks) -> list[int]:
    """Step every active environment through the first `execute_steps` actions of its chunk; returns the envs
    whose episode ended."""
    live, ended = list(chunks), []
    for t in range(execute_steps):
        for i in live:
            if hooks.perturb_at is not None and slots[i]["steps"] == hooks.perturb_at:
                pool.submit(i, "perturb")
                pool.result(i)
            pool.submit(i, "step", chunks[i][t])
        for i in list(live):
            obs, _, terminated, truncated, info = pool.result(i)
            slot = slots[i]
            slot["steps"] += 1
            slot["obs"] = obs
            if hooks.on_frame is not None:
                hooks.on_frame(i, slot["seed"], obs)
            if info.get("success"):
                slot["success"] = True
            if terminated or truncated:
                slot["outcome"] = info.get("outcome", "success" if slot["success"] else "failure")
                live.remove(i)
                ended.append(i)
        if not live:
            break
    return ended


def count_outcomes(rows: list[dict]) -> dict[str, int]:
    """Episodes per outcome label (rows without a label count as 'success' / 'failure'), sorted by label."""
    outcomes: dict[str, int] = {}
    for r in rows:
        label = r.get("outcome") or ("success" if r["success"] else "failure")
        outcomes[label] = outcomes.get(label, 0) + 1
    return dict(sorted(outcomes.items()))


def summarize(rows: list[dict], **fields: Any) -> dict:
    """The eval JSON of DESIGN.md section 4 (success rate with a Wilson 95% interval, per-episode rows)."""
    n, k = len(rows), sum(bool(r["success"]) for r in rows)
    return {**fields, "episodes": n, "successes": k, "success_rate": k / n if n else 0.0,
            "ci95": list(wilson_interval(k, n)), "outcomes": count_outcomes(rows),
            "seeds": [r["seed"] for r in rows], "per_episode": rows}


def write_result(path: Path, result: dict) -> None:
    write_json(path, result)
