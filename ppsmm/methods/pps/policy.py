"""The PPS steered policy: `v_base + gamma (v_task - v_ref)` at every denoising step (paper Eq. 4, Alg. 2)."""
from __future__ import annotations

import numpy as np
import torch

from ppsmm import flow
from ppsmm.feature_cache import share_backbones, shared_frozen_keys
from ppsmm.bases.interface import BasePolicy
from ppsmm.fusion import to_tensors
from ppsmm.methods.pps.paired import PairedExpert, can_pair
from ppsmm.models.flow_policy import FlowPolicy
from ppsmm.policies import ChunkPolicy, Obs, policy_device
from ppsmm.precision import autocast
from ppsmm.specs import SpecError, check_compatible
from ppsmm.steering import check_strength, parse_schedule, steer_pair


def _reuse_last_call(fn: flow.VelocityFn) -> flow.VelocityFn:
    """`fn` that answers a repeated call with the same `(x, k)` tensors from its last result."""
    last: dict[str, tuple] = {}

    def cached(x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
        hit = last.get("call")
        if hit is None or hit[0] is not x or hit[1] is not k:
            last["call"] = (x, k, fn(x, k))
        return last["call"][2]

    return cached


class Steered(ChunkPolicy):
    """PPS: `v_base + steering_strength * w(k) (v_task - v_ref)` at every denoising step, `w` the steering
    `schedule` (`ppsmm.steering.STEERING_SCHEDULES`; `constant`, w = 1, is the paper's rule).

    `reference=None` uses the base itself as the reference (the `pps-no-ref` ablation). Observations are encoded
    once per chunk; the proxies' encoders run under bf16 autocast (where bf16 was asked for), and their two
    action experts run as one
    batched call per denoising step (`PairedExpert`), in bf16 from `PAIRED_BF16_MIN_BATCH` up and in float32
    below it, where bf16's casts cost more than they save (measured on CPU, 2 threads). Velocities are returned
    as float32.

    The proxies run on `device` (default: where the base runs); the denoising state lives there too, and the
    chunk comes back as CPU numpy.
    """

    PAIRED_BF16_MIN_BATCH = 16
    # In fp32 the paired expert pays off only for small batches: on a 2-core AVX2 CPU (no native bf16) a Phone
    # chunk took 104 ms paired against 143 ms in two calls at batch 1, but 2,440 against 2,233 ms at batch 100
    # (`python -m ppsmm.methods.pps.latency`, 2 threads); from this batch on, fp32 chunks make two calls.
    PAIRED_FP32_MAX_BATCH = 16

    def __init__(self, base: BasePolicy, instruction: str, task_proxy: FlowPolicy, reference: FlowPolicy | None,
                 steering_strength: float, bf16: bool | None = None, paired: bool = True,
                 device: torch.device | str | None = None, schedule: str = "constant"):
        for name, proxy in (("task_proxy", task_proxy), ("reference_proxy", reference)):
            if proxy is not None:  # assumption (A1): velocities are only addable in a shared representation
                check_compatible("base", base.action_spec, base.schedule, name, proxy.action_spec, proxy.schedule)
        self.base, self.instruction, self.device = base, instruction, policy_device(base, device)
        # Moved before the paired expert below copies their weights (it keeps them on their device).
        self.task_proxy = task_proxy.to(self.device).eval()
        self.reference = reference.to(self.device).eval() if reference is not None else None
        bf16 = base.bf16 if bf16 is None else bf16  # the base's precision unless asked otherwise
        self.gamma, self.bf16, self.action_spec = check_strength(steering_strength), bf16, base.action_spec
        self.schedule = schedule
        self._weight = parse_schedule(schedule)  # parsed once: a malformed schedule fails here, not at a chunk
        # Cameras whose frozen backbone both proxies share: encoded once per chunk for both.
        self._shared = shared_frozen_keys(self.task_proxy, self.reference) if self.reference is not None else ()
        self._paired: dict[torch.dtype, PairedExpert] = {}
        if paired and self.reference is not None and can_pair(self.task_proxy.expert, self.reference.expert):
            # A bf16 copy only where bf16 runs; elsewhere it would never be called.
            dtypes = (torch.float32, torch.bfloat16) if bf16 else (torch.float32,)
            for dtype in dtypes:
                self._paired[dtype] = PairedExpert(self.task_proxy.expert, self.reference.expert, dtype)

    def _pair_fn(self, obs: Obs, base_fn):
        keys, device = self.task_proxy.obs_encoder.keys, self.device
        tensors = to_tensors(obs, device, keys=keys)
        with autocast(device, self.bf16):
            tensors = share_backbones(self.task_proxy, tensors, self._shared)
            cond_task = self.task_proxy.condition(tensors)
            cond_ref = self.reference.condition(tensors) if self.reference is not None else None
        batch = cond_task.shape[0]
        dtype = (torch.bfloat16 if self.bf16 and batch >= self.PAIRED_BF16_MIN_BATCH
                 else torch.float32)
        if dtype in self._paired and (dtype == torch.bfloat16 or batch < self.PAIRED_FP32_MAX_BATCH):
            expert, conds = self._paired[dtype], torch.stack([cond_task.float(), cond_ref.float()])
            spec = self.action_spec

            def paired(x: torch.Tensor, k: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
                if tuple(x.shape) != (batch, spec.horizon, spec.dim):
                    raise SpecError(f"x: expected ({batch}, {spec.horizon}, {spec.dim}), got {tuple(x.shape)}")
                v = expert(x.to(device), k.to(device), conds).to(x.device)
                return v[0], v[1]

            return paired

        def pair(x: torch.Tensor, k: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            with autocast(device, self.bf16):
                v_task = self.task_proxy.velocity(x, k, cond_task).float().to(x.device)
                v_ref = (self.reference.velocity(x, k, cond_ref).float().to(x.device) if cond_ref is not None
                         else base_fn(x, k))
            return v_task, v_ref

        return pair

    @torch.no_grad()
    def velocity_fn(self, obs: Obs) -> flow.VelocityFn:
        """`v_pps(x, k)` for one chunk's observations, on the device of `x` (the proxies run on `self.device`)."""
        base_fn = self.base.velocity_fn(obs, [self.instruction] * next(iter(obs.values())).shape[0])
        if self.gamma == 0:
            return base_fn
        if self.reference is None:  # pps-no-ref: v_ref is v_base, so query the base once per denoising step
            base_fn = _reuse_last_call(base_fn)
        return steer_pair(base_fn, self._pair_fn(obs, base_fn), self.gamma, self._weight)

    @torch.no_grad()
    def act(self, obs: Obs, noise: torch.Tensor) -> np.ndarray:
        x = flow.sample(self.velocity_fn(obs), noise.to(self.device), self.base.schedule.denoising_steps)
        return self.base.to_physical(x.cpu()).numpy()
