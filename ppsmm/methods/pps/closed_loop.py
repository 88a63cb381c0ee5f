"""Stage-1 observations from the base's own closed loop (`pps.distill.closed_loop_episodes`, `ppsmm.methods.pps.config`).

The reference must match the base wherever steering will query both, and at inference that is where the steered
base goes, not only where the expert's demos went. So, optionally, the base is rolled out alone on the task and the
observation at the start of every chunk joins the demo frames as a stage-1 observation (the base's denoising
trajectories are then computed on them like on the demo frames). Stage 2 still learns from the demos only.

Seeds start at `CLOSED_LOOP_SEED`, apart from the demo seeds (0..) and the evaluation seeds (1000..).
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ppsmm.bases.interface import BasePolicy
from ppsmm.checkpoint import load_tensors, save_tensors
from ppsmm.data import DemoData
from ppsmm.policies import BaseAlone, ChunkPolicy, Obs
from ppsmm.vector_env import VectorTask

CLOSED_LOOP_SEED = 500_000


class RecordingBase(ChunkPolicy):
    """The base alone, keeping the observation `{key: (B, ...)}` of every chunk it is asked for."""

    def __init__(self, base: BasePolicy, instruction: str, keys: Sequence[str]):
        self.alone, self.keys, self.action_spec = BaseAlone(base, instruction), list(keys), base.action_spec
        self.frames: dict[str, list[np.ndarray]] = {k: [] for k in self.keys}

    def act(self, obs: Obs, noise: torch.Tensor) -> np.ndarray:
        for k in self.keys:
            self.frames[k].append(np.asarray(obs[k]).copy())
        return self.alone.act(obs, noise)

    def observations(self) -> dict[str, np.ndarray]:
        """`{key: (N, ...)}` every recorded chunk-start observation, in the order they were asked for."""
        return {k: np.concatenate(v) for k, v in self.frames.items()}


def base_observations(base: BasePolicy, task: str, instruction: str, keys: Sequence[str], episodes: int,
                      cache: Path, num_envs: int = 4, task_overrides: dict | None = None) -> dict[str, np.ndarray]:
    """Chunk-start observations `{key: (N, ...)}` of `episodes` closed-loop episodes of the base alone on `task`
    (seeds `CLOSED_LOOP_SEED + i`; `task_overrides` for tests), computed once and cached in `cache`."""
    if cache.exists():
        return {k: v.numpy() for k, v in load_tensors(cache).items()}
    from ppsmm.evaluation import run_episodes
    recorder = RecordingBase(base, instruction, keys)
    seeds = range(CLOSED_LOOP_SEED, CLOSED_LOOP_SEED + episodes)
    with VectorTask(task, dict(task_overrides or {}), min(num_envs, episodes)) as pool:
        run_episodes(pool, recorder, list(seeds), pool.num_envs, desc="base closed loop")
    frames = recorder.observations()
    save_tensors(cache, {k: torch.from_numpy(v) for k, v in frames.items()})
    return frames


def with_observations(data: DemoData, extra: dict[str, np.ndarray]) -> DemoData:
    """`data` with the frames `extra` appended as one more episode: observations for stage 1 only (their actions
    are zeros and the episode is marked unsuccessful, so nothing treats them as demonstrations). In memory
    (`root` None): derived caches of the demos are never replaced by ones of the extended set."""
    missing = sorted(set(data.obs) - set(extra))
    if missing:
        raise ValueError(f"closed-loop observations lack the dataset's keys {missing}; got {sorted(extra)}")
    n = len(next(iter(extra.values())))
    obs = {k: np.concatenate([v, extra[k].astype(v.dtype, copy=False)]) for k, v in data.obs.items()}
    actions = np.concatenate([data.actions, np.zeros((n, data.actions.shape[1]), data.actions.dtype)])
    episode = int(data.episode_index.max()) + 1 if len(data.episode_index) else 0
    meta = {**data.meta, "episodes": [*data.meta["episodes"],
                                      {"success": False, "instruction": data.instruction, "closed_loop": n}]}
    return DemoData(obs, actions, np.concatenate([data.episode_index, np.full(n, episode, np.int64)]),
                    np.concatenate([data.frame_index, np.arange(n, dtype=np.int64)]), meta)
