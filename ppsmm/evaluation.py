"""Closed-loop evaluation: episode i uses seed `seed_start + i` for every method (identical initial states and
identical initial noise), chunks of H actions of which the first `execute_steps` run, results streamed to JSONL
so a killed evaluation resumes where it stopped."""
from __future__ import annotations

import functools
import math
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch
from tqdm import tqdm

from ppsmm import provenance
from ppsmm.checkpoint import read_json, write_json
from ppsmm.envs import MAX_SEED, make_task, step_unobserved
from ppsmm.episode_log import HOW, EpisodeLog
from ppsmm.machine import float_path
from ppsmm.policies import ChunkPolicy
from ppsmm.output_lock import make_folder
from ppsmm.precision import precision_name
from ppsmm.steering import check_strength
from ppsmm.vector_env import VectorTask
from ppsmm.versioning import commit_at_start

EVAL_FORMAT = 1  # the episode protocol (seeding, chunk noise, execution); bump it and older logs are refused
MAX_EPISODES = 100_000  # beyond this the per-episode rows alone outgrow memory; split over --seed-start ranges
PRIVILEGED = "privileged/"
"""Prefix of the simulator-state entries (the env's `privileged()` dict) that `run_episodes` adds to a chunk's
observations only for a policy whose `reads_privileged` is True: the oracle task proxy of
`ppsmm.diagnostics.privileged`. No other policy's observations ever hold them, and no env computes them unasked."""


def reads_privileged(policy: ChunkPolicy) -> bool:
    """Whether `policy` asks for the env's privileged state (an opt-in attribute; learned policies lack it)."""
    return bool(getattr(policy, "reads_privileged", False))


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score 95% interval for a binomial proportion (well behaved at 0% and 100%)."""
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def paired_comparison(a: list[dict], b: list[dict]) -> dict[str, float | int]:
    """Two methods evaluated on the same seeds, episode by episode (`per_episode` rows with `seed`, `success`).

    Returns `{episodes, both, only_a, only_b, neither, p_value, p_a_better}`, where `p_value` is the exact
    two-sided McNemar test: under "neither method is better" each discordant seed is a fair coin; `p_a_better` is
    its one-sided form, the chance of `only_a` or more of the discordant seeds going to `a` by that coin. Paired on
    seeds it separates two methods that independent Wilson intervals cannot (both rates share each seed's layout
    luck).
    """
    wins_a = {r["seed"]: bool(r["success"]) for r in a}
    wins_b = {r["seed"]: bool(r["success"]) for r in b}
    if wins_a.keys() != wins_b.keys():
        only = sorted(wins_a.keys() ^ wins_b.keys())
        raise ValueError(f"paired comparison: the two evaluations must cover the same seeds; "
                         f"{len(only)} differ (first {only[:5]})")
    only_a = sum(wins_a[s] and not wins_b[s] for s in wins_a)
    only_b = sum(wins_b[s] and not wins_a[s] for s in wins_a)
    both = sum(wins_a[s] and wins_b[s] for s in wins_a)
    discordant, fewer = only_a + only_b, min(only_a, only_b)
    tail = sum(math.comb(discordant, i) for i in range(fewer + 1)) / 2 ** discordant
    a_better = sum(math.comb(discordant, i) for i in range(only_a, discordant + 1)) / 2 ** discordant
    return {"episodes": len(wins_a), "both": both, "only_a": only_a, "only_b": only_b,
            "neither": len(wins_a) - both - only_a - only_b, "p_value": min(1.0, 2 * tail), "p_a_better": a_better}


def chunk_noise(seed: int, chunk: int, horizon: int, dim: int) -> torch.Tensor:
    """The initial noise of chunk `chunk` of the episode with `seed`: the same for every method."""
    g = torch.Generator().manual_seed(seed * 10_007 + chunk)
    return torch.randn(horizon, dim, generator=g)


@dataclass
class EpisodeHooks:
    """Optional per-step hooks: `perturb_at` step index (robustness runs), `on_frame(env_index, seed, obs)`
    (videos)."""

    perturb_at: int | None = None
    on_frame: Callable[[int, int, dict], None] | None = None


class InlinePool:
    """E environments in this process, driven like `ppsmm.vector_env.VectorTask` (`submit(i, command, arg)`, then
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
        elif command == "advance":
            self._pending[index] = step_unobserved(env, arg)
        elif command == "perturb":
            self._pending[index] = env.perturb()
        elif command == "privileged":
            self._pending[index] = env.privileged()
        else:
            raise ValueError(f"unknown env command {command!r}; expected reset, step, advance, perturb or privileged")

    def result(self, index: int) -> Any:
        return self._pending.pop(index)

    def close(self) -> None:
        for env in self.envs:
            env.close()


def run_episodes(envs: Callable[[], Any] | Any, policy: ChunkPolicy, seeds: Sequence[int], num_envs: int = 1,
                 log: EpisodeLog | None = None, hooks: EpisodeHooks = EpisodeHooks(), desc: str = "eval") -> list[dict]:
    """Run one episode per seed on `num_envs` environments in lockstep: the policy is queried once for the batch of
    running episodes, then every environment steps its chunk (subprocess environments step in parallel).

    `envs` is an env factory (environments built here, in this process) or a pool with `submit/result/close` and
    `num_envs` (`ppsmm.vector_env.VectorTask`). Returns rows `{seed, success, steps, outcome[, detail]}` in seed
    order (outcome: the task's label of how the episode ended; detail: its JSON facts, when it gives any); rows
    already in `log` (validated against its key) are not rerun. Each episode depends only on its seed and the
    policy, not on the pool or its width.
    """
    done = log.read() if log is not None else {}
    todo = [s for s in seeds if s not in done]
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
            if reads_privileged(policy):
                _read_privileged(pool, slots, active)
            chunks = _act(policy, [slots[i] for i in active])
            finished = _execute(pool, slots, dict(zip(active, chunks)), policy.action_spec.execute_steps, hooks)
            for i in finished:
                result = {k: slots[i][k] for k in ("seed", "success", "steps", "outcome")}
                if slots[i].get("detail") is not None:
                    result["detail"] = slots[i]["detail"]
                done[result["seed"]] = result
                if log is not None:
                    log.append(result)
                bar.update(1)
                slots[i] = None
    finally:
        bar.close()
        if callable(envs):
            pool.close()
        if log is not None:
            log.close()
    return [done[s] for s in seeds]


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


def _read_privileged(pool, slots: list[dict | None], active: list[int]) -> None:
    """Each active env's `privileged()` state at this chunk's start, into its slot (the envs work in parallel)."""
    for i in active:
        pool.submit(i, "privileged")
    for i in active:
        slots[i]["privileged"] = pool.result(i)


def _act(policy: ChunkPolicy, slots: list[dict]) -> np.ndarray:
    spec = policy.action_spec
    obs = {k: np.stack([s["obs"][k] for s in slots]) for k in slots[0]["obs"]}
    if "privileged" in slots[0]:  # only filled by `_read_privileged`, for a policy that asked; used once
        states = [s.pop("privileged") for s in slots]
        obs.update({PRIVILEGED + k: np.stack([p[k] for p in states]) for k in states[0]})
    noise = torch.stack([chunk_noise(s["seed"], s["chunk"], spec.horizon, spec.dim) for s in slots])
    for s in slots:
        s["chunk"] += 1
    return policy.act(obs, noise)


def _execute(pool, slots: list[dict | None], chunks: dict[int, np.ndarray], execute_steps: int,
             hooks: EpisodeHooks) -> list[int]:
    """Step every active environment through the first `execute_steps` actions of its chunk; returns the envs
    whose episode ended. Only the chunk's last step is observed (the next chunk's first observation), unless a
    frame hook watches every step: the others "advance" (`ppsmm.envs.step_unobserved`: the same episode, without
    rendering; observing was 65-77% of a Phone or Marble step, measured)."""
    live, ended = list(chunks), []
    for t in range(execute_steps):
        command = "step" if t == execute_steps - 1 or hooks.on_frame is not None else "advance"
        for i in live:
            if hooks.perturb_at is not None and slots[i]["steps"] == hooks.perturb_at:
                pool.submit(i, "perturb")
                pool.result(i)
            pool.submit(i, command, chunks[i][t])
        for i in list(live):
            obs, _, terminated, truncated, info = pool.result(i)
            slot = slots[i]
            slot["steps"] += 1
            if obs is not None:
                slot["obs"] = obs
            if hooks.on_frame is not None:
                hooks.on_frame(i, slot["seed"], obs)
            if info.get("success"):
                slot["success"] = True
            if terminated or truncated:
                slot["outcome"] = info.get("outcome", "success" if slot["success"] else "failure")
                slot["detail"] = info.get("detail") or None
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
    """The eval JSON of docs/design.md section 4 (success rate with a Wilson 95% interval, per-episode rows)."""
    n, k = len(rows), sum(bool(r["success"]) for r in rows)
    return {**fields, "episodes": n, "successes": k, "success_rate": k / n if n else 0.0,
            "ci95": list(wilson_interval(k, n)), "outcomes": count_outcomes(rows),
            "seeds": [r["seed"] for r in rows], "per_episode": rows}


def write_result(path: Path, result: dict) -> None:
    write_json(path, result)


def _int_in(option: str, value: Any, lo: int, hi: int, hint: str = "") -> None:
    if type(value) is not int or not lo <= value <= hi:
        raise ValueError(f"{option}: expected an integer from {lo} to {hi}{hint}, got {value!r}")


def check_request(episodes: int, seed_start: int, out: Path, num_envs: int = 1, perturb_at: int | None = None) -> None:
    """Validate an evaluation request before any work or file: a one-line ValueError naming the option."""
    _int_in("--episodes", episodes, 1, MAX_EPISODES, " (split larger evaluations over several --seed-start)")
    _int_in("--seed-start", seed_start, 0, MAX_SEED - episodes + 1, f" for {episodes} episodes")
    _int_in("--num-envs", num_envs, 1, 256)
    if perturb_at is not None:
        _int_in("--perturb-at", perturb_at, 0, 10**9)
    for path in (Path(out), Path(out).with_suffix(".jsonl")):
        if path.is_dir():
            raise ValueError(f"--out {out}: expected a result file, got an existing directory {path}")
    check_writable(Path(out))


def check_writable(out: Path) -> None:
    """Create `out`'s folder and write a probe file in it, so an unwritable `--out` fails before any episode runs
    (a permission, a read-only mount or a full disk), naming the folder."""
    folder = Path(out).parent
    make_folder(folder, f"--out {out}")
    try:
        with tempfile.NamedTemporaryFile(dir=folder, prefix=f".{Path(out).name}.probe-"):
            pass
    except OSError as err:
        raise ValueError(f"--out {out}: its folder {folder} cannot be written ({err.strerror or err})") from None


REPLAYED = ("success", "steps", "outcome")
"""the fields an episode replayed with the same weights on the same machine reproduces exactly."""


def identical_to(rows: Sequence[dict], recorded: Sequence[dict]) -> int:
    """How many of `rows` match the recorded episode of their seed in success, steps and outcome."""
    by_seed = {r["seed"]: r for r in recorded}
    return sum(all(by_seed.get(r["seed"], {}).get(f) == r.get(f) for f in REPLAYED) for r in rows)


def eval_key(task: str, method: str, gamma: float, task_overrides: dict | None = None, perturb_at: int | None = None,
             run: str | None = None, base: str | None = None, machine: dict | None = None,
             steering_schedule: str = "constant", sighted_base: Sequence[str] = ()) -> dict[str, Any]:
    """Everything an episode's outcome depends on besides its seed. The seeds themselves are not part of it: a
    row stands for its seed, so a longer evaluation into the same file reuses the episodes already run.
    `machine` (`ppsmm.machine.float_path`): episodes resumed on another CPU, torch or precision are not mixed in.
    `sighted_base`: the features a base let through by `--allow-sighted-base` reads (`provenance.sighted_base`)."""
    # The schedule and a sighted base are keyed only when set, so earlier evaluations' keys hold.
    optional = {} if steering_schedule == "constant" else {"steering_schedule": steering_schedule}
    if sighted_base:
        optional["sighted_base"] = list(sighted_base)
    return {"format": EVAL_FORMAT, "task": task, "method": method, "gamma": float(gamma), "run": run, "base": base,
            "task_overrides": dict(task_overrides or {}), "perturb_at": perturb_at, "machine": machine, **optional}


def machine_of(policy: ChunkPolicy, device: torch.device | str) -> dict[str, Any]:
    """This process's float path on `device` in the policy's precision (`ChunkPolicy.bf16`), plus the base's own
    (`"base"`) where it computes elsewhere or otherwise (a served base: the server's; "not reported" from a server
    that sends none)."""
    here = float_path(device, policy.bf16)
    base = getattr(policy, "base", None)
    if base is None:
        return here
    theirs = base.machine()
    return here if theirs == here else {**here, "base": theirs or "not reported"}


def evaluate(task: str, policy: ChunkPolicy, method: str, episodes: int, seed_start: int, out: Path, gamma: float,
             num_envs: int = 4, task_overrides: dict | None = None, perturb_at: int | None = None,
             on_frame: Callable[[int, int, dict], None] | None = None, *, run_fingerprint: str | None = None,
             base_fingerprint: str | None = None, restart: bool = False, rerun_seeds: Sequence[int] = (),
             steering_schedule: str = "constant", record: dict[str, Any] | None = None) -> dict:
    """Run and write one evaluation of seeds `seed_start .. seed_start + episodes - 1`, resuming from `out` with
    `.jsonl` when it holds episodes of the same key; returns the result dict (docs/design.md section 4).

    `restart` discards an earlier evaluation in `out`; `rerun_seeds` (e.g. recorded on video) are run again.
    `record`: more entries for the result JSON, outside the key (e.g. the checkpoint folder of `--policy`, whose
    fingerprint is the key's `run`). Another key's episodes in `out` raise KeyMismatch, a bad request ValueError,
    both before any work.
    """
    out = Path(out)
    check_request(episodes, seed_start, out, num_envs, perturb_at)
    gamma = check_strength(gamma)
    if base_fingerprint is None:
        base_fingerprint = provenance.base_fingerprint(getattr(policy, "base", None))
    device = getattr(policy, "device", "cpu")
    sighted = provenance.sighted_base(getattr(policy, "base", None))
    key = eval_key(task, method, gamma, task_overrides, perturb_at, run_fingerprint, base_fingerprint,
                   machine_of(policy, device), steering_schedule, sighted)
    log = EpisodeLog(out.with_suffix(".jsonl"), key)
    if restart:
        discard(out)
    log.read()  # refuses another key's log before any environment starts
    _check_result_file(out, key)
    log.forget(rerun_seeds)
    seeds = list(range(seed_start, seed_start + episodes))
    rows = episodes_of(task, policy, seeds, num_envs, task_overrides or {}, log, EpisodeHooks(perturb_at, on_frame))
    # The result's gamma is the policy's own (None where nothing steers); the key keeps the gamma asked for, as
    # it always has, so that evaluations recorded before (the bench's committed ones among them) still resume.
    result = summarize(rows, task=task, method=method, gamma=policy.gamma, steering_schedule=steering_schedule,
                       seed_start=seed_start,
                       task_overrides=task_overrides or {}, perturb_at=perturb_at, commit=commit_at_start(), key=key,
                       key_id=log.id, rows_ignored=log.ignored, precision=precision_name(enabled=policy.bf16),
                       machine=key["machine"], **(record or {}))
    write_result(out, result)
    return result


def episodes_of(task: str, policy: ChunkPolicy, seeds: Sequence[int], num_envs: int, task_overrides: dict,
                log: EpisodeLog | None = None, hooks: EpisodeHooks = EpisodeHooks()) -> list[dict]:
    """`run_episodes` of registered `task` (with `task_overrides`) on `num_envs` environments: subprocess
    environments when there are several (physics and rendering of E envs run in parallel), else one in-process."""
    desc = f"{task}/{log.key['method']}" if log is not None else task
    if num_envs > 1:
        with VectorTask(task, task_overrides, min(num_envs, len(seeds))) as pool:
            return run_episodes(pool, policy, seeds, pool.num_envs, log, hooks, desc=desc)
    make_env = functools.partial(make_task, task, **task_overrides)
    return run_episodes(make_env, policy, seeds, 1, log, hooks, desc=desc)


def _check_result_file(out: Path, key: dict[str, Any]) -> None:
    """A result JSON of another key is never overwritten (one from before keys, without `key`, may be)."""
    old = read_json(out) if out.is_file() else None
    if isinstance(old, dict) and isinstance(old.get("key"), dict):
        provenance.require_same_key(f"{out}", old["key"], key, HOW)


def discard(out: Path) -> None:
    """Remove an evaluation's own files (`out` and `out.jsonl`), nothing else."""
    Path(out).unlink(missing_ok=True)
    Path(out).with_suffix(".jsonl").unlink(missing_ok=True)
