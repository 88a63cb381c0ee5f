"""The PPS reference stage (paper Sec. 4.3): the base's on-policy denoising trajectories and the velocity
distillation loss on them, for `ppsmm.training.train`. Stage 2 (the task proxy) is flow matching on the demos,
`ppsmm.methods.shared.flow_matching_loss`."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from ppsmm import flow
from ppsmm.augment import NO_AUGMENTATION, AugmentConfig
from ppsmm.bases.interface import BasePolicy
from ppsmm.checkpoint import load_tensors, record_timing, save_tensors
from ppsmm.data import DemoData
from ppsmm.distributed import shard
from ppsmm.feature_cache import frozen_features
from ppsmm.methods.shared import masked_mse, student_observations
from ppsmm.models.flow_policy import FlowPolicy
from ppsmm.methods.pps.config import DistillConfig
from ppsmm.training import LossFn


def base_trajectories(base: BasePolicy, data: DemoData, cache: Path, seed: int = 0, batch: int = 100,
                      rollouts: int = 1) -> dict:
    """Roll the frozen base's sampler out `rollouts` times per demo frame, each from fresh noise, on jittered times.

    Returns (and caches in `cache`, so each trajectory is computed once) `frame (R N,)` (the demo frame of each
    row; rollout r of frame f is row `r N + f`), `x (R N, K, H, A)`, `k (R N, K)`, `v (R N, K, H, A)` and the
    base's clean chunk `actions (R N, H, A)`. Only velocity queries are used. The K visited times are drawn one
    per bin (the authors' jitter), so the reference also sees states off the exact inference grid.
    """
    if cache.exists():
        return load_tensors(cache)
    start_time = time.time()
    g = torch.Generator().manual_seed(seed)
    spec, steps = base.action_spec, base.schedule.denoising_steps
    parts: dict[str, list[torch.Tensor]] = {"x": [], "k": [], "v": [], "actions": []}
    instruction = data.instruction
    for _ in range(rollouts):
        for start in tqdm(range(0, data.num_frames, batch), desc="base trajectories", leave=False):
            idx = np.arange(start, min(start + batch, data.num_frames))
            noise = torch.randn(len(idx), spec.horizon, spec.dim, generator=g)
            times = flow.time_grid(len(idx), steps, jitter=True, generator=g)
            obs = data.observation(idx, list(base.sensor_specs))
            traj = flow.sample_trajectory(base.velocity_fn(obs, [instruction] * len(idx)), noise, steps, times)
            for name in ("x", "k", "v"):
                parts[name].append(getattr(traj, name).transpose(0, 1).contiguous())
            parts["actions"].append(traj.actions)
    out = {name: torch.cat(t) for name, t in parts.items()}
    out["frame"] = torch.arange(data.num_frames).repeat(rollouts)
    save_tensors(cache, out)
    record_timing(cache.parent, "base_trajectories", time.time() - start_time)
    return out


def distillation_loss(reference: FlowPolicy, data: DemoData, traj: dict, batch: int,
                      augmentation: AugmentConfig = NO_AUGMENTATION,
                      config: DistillConfig = DistillConfig()) -> LossFn:
    """Eq. 5: regress v_ref(x_ki, k_i, o') onto v_base(x_ki, k_i, o, l) at the states the base visited. The base's
    trajectories came from the clean observation; `augmentation` applies to the student's `o'` only."""
    rows, steps = traj["k"].shape
    states = torch.arange(1 if config.drop_noise_state else 0, steps)  # visited-state indices in the loss
    features = frozen_features(reference, data, augmentation)

    def loss_fn(step: int, g: torch.Generator):
        if config.all_states:
            row = torch.randint(0, rows, (max(1, batch // len(states)),), generator=g)
            i = states.expand(len(row), -1)  # (b, S)
        else:
            row = torch.randint(0, rows, (batch,), generator=g)
            i = states[torch.randint(0, len(states), (batch,), generator=g)][:, None]  # (B, 1)
        row, i = shard(row), shard(i)  # under torchrun: this rank's slice of the global batch
        obs = student_observations(data, traj["frame"][row].numpy(), reference, features, augmentation, g)
        cond = reference.condition(obs)  # one encoding per observation
        r = row[:, None].expand_as(i).reshape(-1)
        cond = cond.repeat_interleave(i.shape[1], dim=0)
        pred = reference.velocity(traj["x"][r, i.reshape(-1)], traj["k"][r, i.reshape(-1)], cond)
        return masked_mse(pred, traj["v"][r, i.reshape(-1)]), {}

    return loss_fn
