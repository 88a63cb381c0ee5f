"""Pretraining the RGB-only base on the pretraining suite: collect -> train (resumable) -> export.

`ppsmm pretrain-base --out DIR` runs the three stages; each is skipped when its output exists, so a killed run
(even `kill -9`) continues from the last checkpoint when the same command is rerun.
"""
from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import multiprocessing
import os
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ppsmm import flow
from ppsmm.data import DemoData, load_dataset
from ppsmm.models.action_expert import ExpertConfig
from ppsmm.models.flow_policy import ActionNormalizer, FlowPolicy, PolicyConfig
from ppsmm.methods.shared import masked_mse
from ppsmm.specs import ActionSpec, FlowSchedule, SpecError
from ppsmm.training import LossFn, TrainConfig, train

BASE_KEYS = ("rgb/front", "rgb/wrist", "state/ee")  # the base never sees depth, clouds or audio
# ~4M parameters: several times a proxy, and ~170 ms a batch of 64 on 2 cores (docs/design.md section 5).
BASE_POLICY = PolicyConfig(encoders={"rgb": "rgb", "state": "state"}, keys=BASE_KEYS, token_dim=256,
                           expert=ExpertConfig(width=256, depth=4, heads=8), use_instruction=True)


def base_config(width: int, depth: int) -> PolicyConfig:
    """The base's architecture at another size (the size axis of the model card's "what limits the base")."""
    heads = BASE_POLICY.expert.heads
    if width <= 0 or width % heads:
        raise SpecError(f"base width: expected a positive multiple of {heads} (the attention heads), got {width}")
    if depth <= 0:
        raise SpecError(f"base depth: expected a positive number of expert layers, got {depth}")
    expert = dataclasses.replace(BASE_POLICY.expert, width=width, depth=depth)
    return dataclasses.replace(BASE_POLICY, token_dim=width, expert=expert)


class SuiteData:
    """Several task datasets behind one frame index; each frame keeps its own task's instruction."""

    def __init__(self, datasets: Sequence[DemoData]):
        self.datasets = list(datasets)
        for d in self.datasets:
            d.require_keys(BASE_KEYS)
        self.offsets = np.cumsum([0] + [d.num_frames for d in self.datasets])

    @property
    def num_frames(self) -> int:
        return int(self.offsets[-1])

    def locate(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ds = np.searchsorted(self.offsets, idx, side="right") - 1
        return ds, idx - self.offsets[ds]

    def batch(self, idx: np.ndarray, horizon: int) -> tuple[dict[str, np.ndarray], list[str], np.ndarray, np.ndarray]:
        """Observations, instructions, action chunks `(B, H, A)` and valid masks `(B, H)` of global frames."""
        ds, local = self.locate(idx)
        obs = {k: [] for k in BASE_KEYS}
        instr, chunks, valid, order = [], [], [], []
        for d in np.unique(ds):
            sel = np.nonzero(ds == d)[0]
            data = self.datasets[d]
            o = data.observation(local[sel], BASE_KEYS)
            for k in BASE_KEYS:
                obs[k].append(o[k])
            c, v = data.action_chunks(local[sel], horizon)
            chunks.append(c), valid.append(v), order.append(sel)
            instr += [data.instruction] * len(sel)
        inv = np.argsort(np.concatenate(order))
        obs = {k: np.concatenate(v)[inv] for k, v in obs.items()}
        return obs, [instr[i] for i in inv], np.concatenate(chunks)[inv], np.concatenate(valid)[inv]

    def action_stats(self) -> tuple[np.ndarray, np.ndarray]:
        actions = np.concatenate([d.actions for d in self.datasets])
        return actions.mean(0).astype(np.float32), actions.std(0).astype(np.float32)


def suite_loss(policy: FlowPolicy, data: SuiteData, batch: int, normalizer: ActionNormalizer) -> LossFn:
    """Flow matching (Beta(1.5, 1) times, pi0) over frames drawn uniformly from the whole suite."""
    horizon = policy.action_spec.horizon

    def loss_fn(step: int, g: torch.Generator):
        idx = torch.randint(0, data.num_frames, (batch,), generator=g).numpy()
        obs, instr, chunks, valid = data.batch(idx, horizon)
        a = normalizer.normalize(torch.from_numpy(chunks).float())
        eps = torch.randn(a.shape, generator=g)
        k = flow.sample_time(batch, g)
        cond = policy.condition({key: torch.from_numpy(v) for key, v in obs.items()}, instr)
        pred = policy.velocity(flow.noise_actions(a, eps, k), k, cond)
        return masked_mse(pred, flow.velocity_target(a, eps), torch.from_numpy(valid)), {}

    return loss_fn


def load_suite(data_dir: Path, task_names: Sequence[str]) -> SuiteData:
    missing = [t for t in task_names if not (data_dir / t).exists()]
    if missing:
        raise SpecError(f"pretraining data: missing datasets {missing} under {data_dir}")
    return SuiteData([load_dataset(data_dir / t) for t in task_names])


def build_base(data: SuiteData, config: PolicyConfig = BASE_POLICY) -> tuple[FlowPolicy, ActionNormalizer]:
    specs = {k: data.datasets[0].sensor_specs[k] for k in BASE_KEYS}
    action = ActionSpec(dim=data.datasets[0].action_dim)
    policy = FlowPolicy(specs, action, config, FlowSchedule())
    mean, std = data.action_stats()
    return policy, ActionNormalizer(torch.from_numpy(mean), torch.from_numpy(std))


def train_base(data: SuiteData, out_dir: Path, cfg: TrainConfig, config: PolicyConfig = BASE_POLICY
               ) -> tuple[FlowPolicy, ActionNormalizer, dict]:
    torch.manual_seed(cfg.seed)  # identical initialisation on resume (weights are then overwritten anyway)
    policy, normalizer = build_base(data, config)
    start = time.time()
    progress = train(policy, suite_loss(policy, data, cfg.batch_size, normalizer), cfg, out_dir, desc="pretrain base")
    progress["session_seconds"] = time.time() - start
    return policy, normalizer, progress


SUITE_SEED = 100_000  # pretraining seeds never overlap the evaluation seeds (1000+) or demo seeds (0+)


def _collect_one(task: str, episodes: int, out: Path, seed: int) -> str:
    """One task's demos in a collection worker process (one thread: the workers share the cores)."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    torch.set_num_threads(1)
    return _collect_task(task, episodes, out, seed)


def _collect_task(task: str, episodes: int, out: Path, seed: int) -> str:
    from ppsmm.collection import collect
    tally = collect(task, episodes, out, seed=seed, progress=False,
                    command=f"ppsmm collect --task {task} --episodes {episodes} --out {out} --seed {seed}")
    return f"{task}: {tally.line()}"


def collect_suite(data_dir: Path, names: list[str], episodes: int, workers: int) -> None:
    """Each task's dataset is written atomically, so a killed collection redoes only unfinished tasks."""
    todo = [(t, i) for i, t in enumerate(names) if not (data_dir / t).exists()]
    if not todo:
        return
    if workers == 1:  # here, in order: a pool of one only adds a spawned interpreter's start (~3.5 s)
        for t, i in todo:
            print(_collect_task(t, episodes, data_dir / t, SUITE_SEED + 10_000 * i), flush=True)
        return
    ctx = multiprocessing.get_context("spawn")  # EGL contexts must be created inside each worker
    with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
        futures = [pool.submit(_collect_one, t, episodes, data_dir / t, SUITE_SEED + 10_000 * i) for t, i in todo]
        for future in cf.as_completed(futures):
            print(future.result(), flush=True)
