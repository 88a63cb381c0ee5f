"""The base's own clean chunks on the demo frames, sampled once with a fixed noise seed and cached."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from ppsmm.bases.interface import BasePolicy
from ppsmm.checkpoint import load_tensors, record_timing, save_tensors
from ppsmm.data import DemoData


def base_chunks(base: BasePolicy, data: DemoData, cache: Path, seed: int = 0, batch: int = 100) -> torch.Tensor:
    """`base.sample` on every demo frame from noise drawn with `seed`: normalised chunks `(N, H, A)`.

    Only forward queries of the base are used (as for PPS's base trajectories), and the result is cached
    in `cache` (safetensors: `actions (N, H, A)`, `noise (N, H, A)`), so each chunk is computed once per run.
    """
    if cache.exists():
        return load_tensors(cache)["actions"]
    start_time = time.time()
    g = torch.Generator().manual_seed(seed)
    spec, keys = base.action_spec, list(base.sensor_specs)
    noise = torch.randn(data.num_frames, spec.horizon, spec.dim, generator=g)
    parts = []
    for start in range(0, data.num_frames, batch):
        idx = np.arange(start, min(start + batch, data.num_frames))
        parts.append(base.sample(data.observation(idx, keys), [data.instruction] * len(idx), noise[idx]))
    actions = torch.cat(parts).float()
    save_tensors(cache, {"actions": actions, "noise": noise})
    record_timing(cache.parent, "base_chunks", time.time() - start_time)
    return actions
