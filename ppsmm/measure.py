"""What the bench measures besides success: chunk latency of any policies side by side, velocity alignment
along the steered denoising path (paper Sec. "Analysis": ref-base, task-ref, task-base, tuned-base cosines), and
the per-step record the steering figure draws. Velocity fields come from the methods
(`Method.load_velocity_fields`)."""
from __future__ import annotations

from typing import Callable, Mapping

import numpy as np
import torch

from ppsmm import flow
from ppsmm.bases.interface import BasePolicy
from ppsmm.bases.latency import time_calls_ms
from ppsmm.data import DemoData
from ppsmm.evaluation import chunk_noise
from ppsmm.policies import ChunkPolicy
from ppsmm.steering import steered_velocity

VelocityFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
PAIRS = (("ref", "base"), ("task", "ref"), ("task", "base"), ("tuned", "base"))


def chunk_ms(policy: ChunkPolicy, obs: dict[str, np.ndarray], chunks: int, warmup: int = 3) -> np.ndarray:
    """Wall time in ms of `chunks` calls of `policy.act` `(chunks,)`, after `warmup` untimed calls; call i draws
    its noise from seed i."""
    batch = next(iter(obs.values())).shape[0]
    spec = policy.action_spec
    noises = [torch.randn(batch, spec.horizon, spec.dim, generator=torch.Generator().manual_seed(i))
              for i in range(warmup + chunks)]  # drawn before timing: only the policy is timed
    return time_calls_ms(lambda i: policy.act(obs, noises[i]), chunks, warmup)


def time_policies(policies: dict[str, ChunkPolicy], data: DemoData, batches: tuple[int, ...], chunks: int) -> dict:
    """p50/p99 chunk latency (ms) `{name: {"batch_B": {p50_ms, p99_ms}}}` of each policy on the same demo
    observations, all policies timed at one batch size before the next, so they see the same machine load."""
    out: dict[str, dict] = {name: {} for name in policies}
    for batch in batches:
        obs = data.observation(np.arange(batch) % data.num_frames)
        for name, policy in policies.items():
            t = chunk_ms(policy, obs, chunks)
            out[name][f"batch_{batch}"] = {"p50_ms": float(np.percentile(t, 50)), "p99_ms": float(np.percentile(t, 99))}
    return out


def frame_sample(data: DemoData, count: int, seed: int = 0) -> np.ndarray:
    """`count` demo frames drawn without replacement (fixed seed), sorted."""
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(data.num_frames, size=min(count, data.num_frames), replace=False))


def _cosine(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cosine similarity of flattened chunk velocities `(B, H, A)` -> `(B,)`."""
    return torch.nn.functional.cosine_similarity(a.flatten(1), b.flatten(1), dim=1, eps=1e-8)


@torch.no_grad()
def steered_path(base: BasePolicy, instruction: str, fields: Mapping[str, VelocityFn], obs: dict[str, np.ndarray],
                 gamma: float, seed: int = 0) -> dict[str, torch.Tensor]:
    """Follow the steered sampler `v_base + gamma (v_task - v_ref)` (`fields` holds "task" and "ref", and any
    others to record) from episode-style noise and record, at every visited `(x_k, k)`, the base's and every
    field's velocity and the steered one: `{name: (K, B, H, A)}`, plus `x` and `k`."""
    batch = next(iter(obs.values())).shape[0]
    spec = base.action_spec
    fns = {"base": base.velocity_fn(obs, [instruction] * batch), **fields}
    record: dict[str, list] = {name: [] for name in [*fns, "steered", "x", "k"]}

    def steered(x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        values = {name: fn(x, k).float() for name, fn in fns.items()}
        v = steered_velocity(values["base"], values["task"], values["ref"], gamma)
        for name, value in values.items():
            record[name].append(value)
        record["steered"].append(v), record["x"].append(x), record["k"].append(k)
        return v

    noise = torch.stack([chunk_noise(seed + i, 0, spec.horizon, spec.dim) for i in range(batch)])
    final = flow.sample(steered, noise, base.schedule.denoising_steps)
    out = {name: torch.stack(values) for name, values in record.items()}
    out["actions"] = final
    return out


def alignment(path: dict[str, torch.Tensor]) -> dict:
    """Mean cosine similarity per pair over frames and steps, and per denoising step (paper's alignment analysis)."""
    out = {}
    for a, b in PAIRS:
        if a not in path or b not in path:
            continue
        steps = path[a].shape[0]
        per_step = [float(_cosine(path[a][i], path[b][i]).mean()) for i in range(steps)]
        out[f"{a}-{b}"] = {"mean": float(np.mean(per_step)), "per_step": per_step}
    return out
