"""DSRL's offline data: chunk-level transitions `(s, a, r, s', done)` from the demos and from base rollouts.

A transition starts at a chunk start `s`, executes `execute_steps` actions of the chunk `a (H, A)` (normalised, the
whole chunk the policy produced), and lands in `s'`. Reward is sparse: 1 for the chunk during which the task's
success criterion first holds (the episode ends there), else 0; `done` marks an episode's last chunk.
Stored as `.npz` (no pickle): `obs:<modality>.<name>`, `next:<modality>.<name>`, `actions`, `reward`, `done`.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch

from ppsmm.data import DemoData
from ppsmm.evaluation import chunk_noise
from ppsmm.models.flow_policy import ActionNormalizer
from ppsmm.policies import ChunkPolicy

ROLLOUT_SEED_START = 500_000  # disjoint from evaluation seeds (1000+) and demo seeds (0+)


@dataclass
class Transitions:
    """`obs`, `next_obs`: key -> (N, *shape); `actions` (N, H, A) normalised float32; `reward`, `done` (N,) float32."""

    obs: dict[str, np.ndarray]
    next_obs: dict[str, np.ndarray]
    actions: np.ndarray
    reward: np.ndarray
    done: np.ndarray

    def __len__(self) -> int:
        return len(self.actions)


def concat(parts: Sequence[Transitions]) -> Transitions:
    keys = list(parts[0].obs)
    return Transitions({k: np.concatenate([p.obs[k] for p in parts]) for k in keys},
                       {k: np.concatenate([p.next_obs[k] for p in parts]) for k in keys},
                       *(np.concatenate([getattr(p, f) for p in parts]) for f in ("actions", "reward", "done")))


def demo_transitions(data: DemoData, keys: Sequence[str], horizon: int, execute: int,
                     normalizer: ActionNormalizer) -> Transitions:
    """Chunks starting every `execute` frames of each demo; the last chunk of an episode is `done`, rewarded 1
    if the episode succeeded (a demo ends at its success step)."""
    starts, nexts, done, reward = [], [], [], []
    for e, (lo, hi) in enumerate(data.episode_bounds):
        s = np.arange(lo, hi, execute)
        last = s + execute >= hi
        starts.append(s), nexts.append(np.minimum(s + execute, hi - 1)), done.append(last)
        reward.append(last & bool(data.episode_success[e]))
    s, n = np.concatenate(starts), np.concatenate(nexts)
    chunks, _ = data.action_chunks(s, horizon)  # past the end: the last action repeated
    actions = normalized(normalizer, chunks)
    return Transitions(data.observation(s, keys), data.observation(n, keys), actions,
                       np.concatenate(reward).astype(np.float32), np.concatenate(done).astype(np.float32))


def normalized(normalizer: ActionNormalizer, chunks: np.ndarray) -> np.ndarray:
    """Physical chunks `(N, H, A)` -> the base's normalised representation, float32."""
    return normalizer.normalize(torch.from_numpy(np.asarray(chunks, np.float32))).numpy()


def _rollout(env: Any, policy: ChunkPolicy, seed: int, keys: Sequence[str]) -> list[dict[str, Any]]:
    """One episode with the episode-seeded chunk noise of `ppsmm.evaluation` (so rollouts are reproducible)."""
    spec = policy.action_spec
    obs, _ = env.reset(seed=seed)
    rows, chunk, over = [], 0, False
    while not over:
        noise = chunk_noise(seed, chunk, spec.horizon, spec.dim)[None]
        actions = policy.act({k: obs[k][None] for k in keys}, noise)[0]
        row: dict[str, Any] = {"obs": {k: obs[k] for k in keys}, "actions": actions, "reward": 0.0}
        for action in actions[:spec.execute_steps]:
            obs, _, terminated, truncated, info = env.step(action)
            over = bool(terminated or truncated)
            if info.get("success"):
                row["reward"] = 1.0
            if over:
                break
        row.update(next={k: obs[k] for k in keys}, done=float(over))
        rows.append(row)
        chunk += 1
    return rows


def rollout_transitions(make_env: Callable[[], Any], policy: ChunkPolicy, seeds: Sequence[int], keys: Sequence[str],
                        normalizer: ActionNormalizer) -> Transitions:
    """Roll `policy` (the base alone) out once per seed, labelled by the task's success."""
    env, rows = make_env(), []
    try:
        for seed in seeds:
            rows += _rollout(env, policy, seed, keys)
    finally:
        env.close()
    actions = normalized(normalizer, np.stack([r["actions"] for r in rows]))
    return Transitions({k: np.stack([r["obs"][k] for r in rows]) for k in keys},
                       {k: np.stack([r["next"][k] for r in rows]) for k in keys}, actions,
                       np.array([r["reward"] for r in rows], np.float32), np.array([r["done"] for r in rows], np.float32))


def save_transitions(path: Path, tr: Transitions) -> None:
    arrays = {f"obs:{k.replace('/', '.')}": v for k, v in tr.obs.items()}
    arrays.update({f"next:{k.replace('/', '.')}": v for k, v in tr.next_obs.items()})
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.npz")
    np.savez_compressed(tmp, actions=tr.actions, reward=tr.reward, done=tr.done, **arrays)
    tmp.replace(path)  # atomic: a killed collection leaves no half-written file


def load_transitions(path: Path) -> Transitions:
    with np.load(path, allow_pickle=False) as z:
        def group(prefix: str) -> dict[str, np.ndarray]:
            return {n[len(prefix):].replace(".", "/", 1): z[n] for n in z.files if n.startswith(prefix)}
        return Transitions(group("obs:"), group("next:"), z["actions"], z["reward"], z["done"])


def batch(tr: Transitions, idx: np.ndarray) -> dict[str, Any]:
    """Tensors of the transitions `idx`: `obs`, `next_obs` dicts, `actions (B, H, A)`, `reward`, `done (B,)`."""
    def obs(d: Mapping[str, np.ndarray]) -> dict[str, torch.Tensor]:
        return {k: torch.from_numpy(np.ascontiguousarray(v[idx])) for k, v in d.items()}
    return {"obs": obs(tr.obs), "next_obs": obs(tr.next_obs), "actions": torch.from_numpy(tr.actions[idx]),
            "reward": torch.from_numpy(tr.reward[idx]), "done": torch.from_numpy(tr.done[idx])}
