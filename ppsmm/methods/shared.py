"""What several methods share, and the only module a method folder imports from another part of `ppsmm.methods`
besides the contract (`ppsmm.methods.common`): the proxy architecture, training batches and the flow-matching
loss on demos, the resumable stage trainer, and a proxy-architecture policy sampled on its own."""
from __future__ import annotations

import copy
import time
from pathlib import Path
from typing import Callable, Mapping, Sequence, TypeVar

import numpy as np
import torch
from torch import nn

from ppsmm.augment import NO_AUGMENTATION, AugmentConfig, augment
from ppsmm import distributed, flow
from ppsmm.bases.interface import BasePolicy
from ppsmm.checkpoint import read_json, write_json
from ppsmm.methods.context import DEFAULT_PROXY, RunContext
from ppsmm.data import DemoData
from ppsmm.distributed import shard
from ppsmm.feature_cache import frozen_backbone_ids, frozen_features, frozen_parameters, with_features
from ppsmm.fusion import to_tensors
from ppsmm.models.flow_policy import ActionNormalizer, FlowPolicy, PolicyConfig
from ppsmm.policies import ChunkPolicy, Obs
from ppsmm.policy_io import load_policy, policy_config_json, save_policy_weights
from ppsmm.precision import autocast
from ppsmm.methods.run_record import STAGE_CONFIG, finished_stage, stage_done, weight_digests
from ppsmm.specs import SensorSpec, SpecError, check_compatible
from ppsmm.training import LossFn, TrainConfig, seed_everything, train


M = TypeVar("M", bound=nn.Module)

# ----- the proxy architecture (paper App. "Network Details": the same for reference and task proxy;
# its default config, `DEFAULT_PROXY`, is part of the run context)

def build_proxy(task_specs: Mapping[str, SensorSpec], base: BasePolicy, config: PolicyConfig = DEFAULT_PROXY,
                name: str = "proxy") -> FlowPolicy:
    """A proxy over the task's sensors with the base's action spec and schedule, checked against (A1)."""
    proxy = FlowPolicy(task_specs, base.action_spec, config, base.schedule)
    check_compatible("base", base.action_spec, base.schedule, name, proxy.action_spec, proxy.schedule)
    return proxy


def copy_proxy(reference: FlowPolicy) -> FlowPolicy:
    """Stage 2 starts from an exact copy of the reference (paper Alg. 1, line 2), every weight trainable but what
    an encoder holds frozen (`freeze_backbone`: its backbone and what ships with it, such as the object tokens'
    detector), which stays as it was in stage 1 and in every other method."""
    task = copy.deepcopy(reference)
    for p in task.parameters():
        p.requires_grad_(True)
    for p in frozen_parameters(task):
        p.requires_grad_(False)
    return task


# ----- training batches from in-memory demos

def random_frames(data: DemoData, batch: int, generator: torch.Generator) -> np.ndarray:
    return torch.randint(0, data.num_frames, (batch,), generator=generator).numpy()


def observation_batch(data: DemoData, idx: np.ndarray, keys: Sequence[str]) -> dict[str, torch.Tensor]:
    """`{key: (B, *shape)}` tensors of the frames `idx`."""
    return to_tensors(data.observation(idx, keys))


def student_observations(data: DemoData, idx: np.ndarray, policy: FlowPolicy, features: Mapping[str, torch.Tensor],
                         augmentation: AugmentConfig, g: torch.Generator) -> dict[str, torch.Tensor]:
    """What a training student sees of frames `idx`: its sensors augmented, frozen cameras as their cached feature
    maps (`ppsmm.feature_cache.frozen_features`: of the clean frames, or of one of their cached augmented views
    when `augmentation.cached_views` is set)."""
    live = [k for k in policy.obs_encoder.keys if k not in features]
    return with_features(augment(observation_batch(data, idx, live), augmentation, g), features, idx, g)


def action_batch(data: DemoData, idx: np.ndarray, horizon: int, normalizer: ActionNormalizer
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised action chunks `(B, H, A)` starting at `idx` and the valid mask `(B, H)` (False past the end)."""
    chunks, valid = data.action_chunks(idx, horizon)
    return normalizer.normalize(torch.from_numpy(chunks).float()), torch.from_numpy(valid)


def masked_mse(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Mean squared error over `(B, H, A)`, ignoring chunk steps past an episode's end when `valid (B, H)` is given.
    Targets and mask (built on the CPU) are moved to `pred`'s device, where the loss is computed.

    Under torchrun the masked mean is over the *global* batch's valid steps: each rank divides its sum by the
    ranks' mean count (one all-reduce), so the ranks' losses, averaged as their gradients are, are one process's
    loss even when the ranks' slices hold different numbers of valid steps."""
    err = (pred.float() - target.to(pred.device).float()).pow(2).mean(dim=-1)
    if valid is None:
        return err.mean()
    w = valid.to(pred.device).float()
    if distributed.current() is None:
        return (err * w).sum() / w.sum().clamp_min(1.0)
    mean_count = distributed.mean_over_ranks(w.sum().reshape(1))[0]
    return (err * w).sum() / mean_count.clamp_min(1.0 / distributed.world_size())


AuxiliaryLoss = Callable[[np.ndarray, torch.Tensor], torch.Tensor]
"""`(frame rows (B,), conditioning tokens (B, T, D)) -> scalar` added to a flow-matching loss."""


def flow_matching_loss(policy: FlowPolicy, data: DemoData, batch: int, normalizer: ActionNormalizer,
                       targets: torch.Tensor | None = None,
                       augmentation: AugmentConfig = NO_AUGMENTATION,
                       auxiliary: AuxiliaryLoss | None = None) -> LossFn:
    """Eq. 6: `||v(x_k, k, o) - (eps - a)||^2`, k ~ Beta(1.5, 1) (pi0), on demo chunks in the base's normalised
    action space. With `targets (N, H, A)` the chunks are those instead of the demos (the `pps-no-vel` ablation
    fits the base's clean predictions). `augmentation` transforms the policy's observations (never the base's).
    `auxiliary` adds a term computed from the same batch's conditioning (logged as `aux`; no method uses one, the
    auxiliary-target diagnostic does)."""
    horizon = policy.action_spec.horizon
    features = frozen_features(policy, data, augmentation)

    def loss_fn(step: int, g: torch.Generator):
        idx = random_frames(data, batch, g)
        if targets is None:
            a, valid = action_batch(data, idx, horizon, normalizer)
        else:
            a, valid = targets[torch.from_numpy(idx)].float(), None
        eps = torch.randn(a.shape, generator=g)
        k = flow.sample_time(len(idx), g)
        # Under torchrun each rank keeps its slice of the global batch (`ppsmm.distributed`; alone: all of it).
        idx, a, eps, k = shard(idx), shard(a), shard(eps), shard(k)
        valid = None if valid is None else shard(valid)
        cond = policy.condition(student_observations(data, idx, policy, features, augmentation, g))
        pred = policy.velocity(flow.noise_actions(a, eps, k), k, cond)
        loss = masked_mse(pred, flow.velocity_target(a, eps), valid)
        if auxiliary is None:
            return loss, {}
        extra = auxiliary(idx, cond)
        return loss + extra, {"aux": float(extra.detach())}

    return loss_fn


# ----- the resumable stage trainer

def train_stage(ctx: RunContext, name: str, build: Callable[[], M], loss: Callable[[M], LossFn],
                save: Callable[[Path, M], dict], load: Callable[[Path], M | None] = lambda d: None,
                train_cfg: TrainConfig | None = None) -> M | None:
    """Train `build()`, moved to `ctx.device`, with `ppsmm.training.train` into `run_dir/name/` (resumable after a
    kill), then `save(model_dir, module)` (writes the weights, returns the config) and write `model_dir/config.json`
    last. Built on the CPU first, so the same seed gives the same initial weights on every device.

    A finished stage is not retrained: `load(model_dir)` is returned instead. The config gets `meta.train_seconds`,
    which `ppsmm.methods.common.stage_seconds` sums into `run.json`.
    """
    model_dir = ctx.run_dir / name / "model"
    if finished_stage(model_dir):
        return load(model_dir)
    cfg = (train_cfg or ctx.train).for_stage(name)  # the stage's own peak lr (TrainConfig.stage_lr)
    seed_everything(cfg.seed, stage=name)  # same initial weights whether resumed or not
    module, start = build().to(ctx.device), time.time()
    # The bar names the run too: plain LoRA and LoRA-MM share the stage name "lora_mm".
    progress = train(module, loss(module), cfg, ctx.run_dir / name, desc=f"{ctx.task}/{ctx.run_dir.name}/{name}",
                     curves=ctx.curves(name))
    if distributed.is_writer():  # under torchrun rank 0 saves; every rank holds the same weights
        config = save(model_dir, module)
        config["meta"] = {**config.get("meta", {}), "stage": name, "task": ctx.task, "steps": cfg.steps,
                          "lr": cfg.lr, "train_seconds": progress["seconds"],
                          "paused_seconds": progress.get("paused_seconds"),  # left out of train_seconds
                          "flops_per_step": progress.get("flops_per_step"), "machines": progress.get("machines"),
                          "weights": weight_digests(model_dir)}
        write_json(model_dir / STAGE_CONFIG, config)
    distributed.barrier()  # the stage is saved before any rank moves on
    ctx.stage_seconds[name] = time.time() - start
    return module


def trained_parameters(policy: FlowPolicy) -> int:
    """The parameters a stage trains: those that take gradients, frozen backbones left out (their features are
    cached, so they never get one, whatever their flag). PPS's `lowrank` task proxy trains its delta and the new
    sensors' encoders only, which its saved (merged) weights no longer tell: the count is recorded at the save."""
    frozen = frozen_backbone_ids(policy)
    return sum(p.numel() for p in policy.parameters() if p.requires_grad and id(p) not in frozen)


def train_policy_stage(ctx: RunContext, name: str, build: Callable[[], FlowPolicy],
                       loss: Callable[[FlowPolicy], LossFn], train_cfg: TrainConfig | None = None) -> FlowPolicy:
    """`train_stage` for a FlowPolicy, saved with the run's action normaliser (`ppsmm.policy_io`; a low-rank
    delta merged) and the count of the parameters it trained (`meta.trainable_parameters`)."""
    def save(model_dir: Path, policy: FlowPolicy) -> dict:
        save_policy_weights(model_dir, policy)
        return policy_config_json(policy, ctx.normalizer, {"trainable_parameters": trained_parameters(policy)})

    return train_stage(ctx, name, build, loss, save, lambda d: load_policy(d)[0], train_cfg)


def load_proxy(model_dir: Path, base: BasePolicy, name: str) -> FlowPolicy:
    """A saved proxy-architecture policy that acts in `base`'s action representation: its saved normaliser must be
    the base's (assumption (A1): velocities are only comparable in one normalised action space)."""
    policy, saved, _ = load_policy(model_dir)
    expected = base.normalizer
    for what in ("mean", "std"):
        if not torch.allclose(getattr(saved, what), getattr(expected, what), rtol=0.0, atol=1e-6):
            raise SpecError(f"{name} ({model_dir}): (A1) action {what} must be the base's "
                            f"{getattr(expected, what).tolist()}, got {getattr(saved, what).tolist()}")
    return policy


def flow_policy_parameters(run_dir: Path, stages: Sequence[str]) -> dict[str, int]:
    """Trainable parameters of each finished FlowPolicy stage of a run (`stage -> count`): as recorded when it was
    saved, else (a stage saved before counts were recorded) counted on the loaded policy."""
    out = {}
    for stage in stages:
        model_dir = Path(run_dir) / stage / "model"
        if stage_done(model_dir):
            recorded = read_json(model_dir / STAGE_CONFIG).get("meta", {}).get("trainable_parameters")
            out[stage] = int(recorded) if recorded is not None else load_policy(model_dir)[0].trainable_parameters()
    return out


# ----- a proxy-architecture policy on its own

class ProxyAlone(ChunkPolicy):
    """A proxy-architecture policy sampled on its own (Specialist; PPS's task proxy as a diagnostic), mapped to
    physical actions by the normaliser it was saved with."""

    def __init__(self, policy: FlowPolicy, normalizer: ActionNormalizer, bf16: bool = False,
                 device: torch.device | str = "cpu"):
        self.device = torch.device(device)
        self.policy, self.normalizer, self.bf16 = policy.to(self.device).eval(), normalizer, bf16
        self.action_spec = policy.action_spec

    @classmethod
    def load(cls, model_dir: Path, device: torch.device | str = "cpu", bf16: bool = False) -> "ProxyAlone":
        policy, normalizer, _ = load_policy(model_dir)
        return cls(policy, normalizer, bf16=bf16, device=device)

    @torch.no_grad()
    def act(self, obs: Obs, noise: torch.Tensor) -> np.ndarray:
        """Sampled on `self.device` from `noise` (wherever it is); the chunk comes back as CPU numpy."""
        with autocast(self.device, self.bf16):
            cond = self.policy.condition(to_tensors(obs, keys=self.policy.obs_encoder.keys))
            x = flow.sample(lambda x, k: self.policy.velocity(x, k, cond).float(), noise.to(self.device),
                            self.policy.schedule.denoising_steps)
        return self.normalizer.unnormalize(x.float().cpu()).numpy().astype(np.float32)
