"""What the bench measures besides success and latency (`ppsmm.pps.latency.time_policies`): velocity alignment
along the steered denoising path (paper Sec. "Analysis": ref-base, task-ref, task-base, tuned-base cosines), and
the per-step record the steering figure draws."""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch

from ppsmm import flow
from ppsmm.bases.interface import BasePolicy
from ppsmm.data import DemoData
from ppsmm.evaluation import chunk_noise
from ppsmm.fusion import to_tensors
from ppsmm.models.flow_policy import FlowPolicy
from ppsmm.steering import steered_velocity

VelocityFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
PAIRS = (("ref", "base"), ("task", "ref"), ("task", "base"), ("tuned", "base"))


def frame_sample(data: DemoData, count: int, seed: int = 0) -> np.ndarray:
    """`count` demo frames drawn without replacement (fixed seed), sorted."""
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(data.num_frames, size=min(count, data.num_frames), replace=False))


def proxy_fn(policy: FlowPolicy, obs: dict[str, np.ndarray]) -> VelocityFn:
    """A proxy's velocity function for fixed observations (float32: this is analysis, not inference)."""
    cond = policy.condition(to_tensors(obs, keys=policy.obs_encoder.keys))
    return lambda x, k: policy.velocity(x, k, cond).float()


def tuned_fn(tuned, obs: dict[str, np.ndarray], instruction: str) -> VelocityFn:
    """The LoRA-tuned base's velocity function (a `LoRAMMPolicy` without a new encoder)."""
    cond = tuned.condition(to_tensors(obs, keys=tuned.obs_keys), [instruction] * next(iter(obs.values())).shape[0])
    return lambda x, k: tuned.velocity(x, k, cond).float()


def _cosine(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cosine similarity of flattened chunk velocities `(B, H, A)` -> `(B,)`."""
    return torch.nn.functional.cosine_similarity(a.flatten(1), b.flatten(1), dim=1, eps=1e-8)


@torch.no_grad()
def steered_path(base: BasePolicy, instruction: str, task: FlowPolicy, reference: FlowPolicy,
                 obs: dict[str, np.ndarray], gamma: float, seed: int = 0,
                 extra: dict[str, VelocityFn] | None = None) -> dict[str, torch.Tensor]:
    """Follow the steered sampler from episode-style noise and record, at every visited `(x_k, k)`, the base,
    reference, task (and `extra`) velocities and the steered one: `{name: (K, B, H, A)}`, plus `x` and `k`."""
    batch = next(iter(obs.values())).shape[0]
    spec = base.action_spec
    fns = {"base": base.velocity_fn(obs, [instruction] * batch), "ref": proxy_fn(reference, obs),
           "task": proxy_fn(task, obs), **(extra or {})}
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
