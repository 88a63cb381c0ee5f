"""PPS and its three ablations (paper Sec. 4; docs/design.md section 1): stage 1 distils the frozen base's velocities
into a reference proxy that sees the task's sensors, stage 2 fine-tunes a copy of it on the demos into the task
proxy, and inference steers the base by their difference."""
from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np
import torch

from ppsmm.bases.interface import BasePolicy
from ppsmm.distributed import writer_first
from ppsmm.fusion import to_tensors
from ppsmm.methods.common import LoadOptions, Method, RunContext, VelocityFn
from ppsmm.data import DemoData
from ppsmm.methods.pps.recipes import anchored, apply_recipe, new_sensor_keys
from ppsmm.methods.pps.config import PPSConfig
from ppsmm.methods.pps.closed_loop import base_observations, with_observations
from ppsmm.methods.pps.policy import Steered
from ppsmm.methods.pps.stages import base_trajectories, distillation_loss
from ppsmm.methods.shared import (ProxyAlone, build_proxy, copy_proxy, flow_matching_loss, flow_policy_parameters,
                                  load_proxy, train_policy_stage)
from ppsmm.models.flow_policy import FlowPolicy
from ppsmm.policies import ChunkPolicy, policy_device
from ppsmm.registry import METHODS
from ppsmm.train_checkpoint import load_snapshot, snapshot_steps

TASK_STAGE = "task"
TASK_PROXY = "task-proxy"  # diagnostic: the task proxy sampled on its own (can the proxy do the task at all?)


def proxy_fn(policy: FlowPolicy, obs: Mapping[str, np.ndarray]) -> VelocityFn:
    """A proxy's velocity function for fixed observations (float32: this is analysis, not inference)."""
    cond = policy.condition(to_tensors(obs, keys=policy.obs_encoder.keys))
    return lambda x, k: policy.velocity(x, k, cond).float()


class _PPSFamily(Method):
    """Shared training: stage 1 (reference) then stage 2 (task proxy); subclasses change one piece."""

    Config = PPSConfig
    reference_stage = "reference"
    uses_steering_strength = True
    # A snapshot step is one of stage 2: stage 2 starts from the *final* reference, so PPS at step s is the final
    # reference with the task proxy after s steps of stage 2.
    loads_snapshots = True

    @property
    def stages(self) -> tuple[str, ...]:  # type: ignore[override]  # a subclass may rename its reference stage
        return (self.reference_stage, TASK_STAGE)

    def _distill_data(self, ctx: RunContext) -> DemoData:
        """Stage 1's observations: the demo frames, plus the base's own closed-loop frames when asked for."""
        if not self.config.distill.closed_loop_episodes:
            return ctx.data
        extra = writer_first(lambda: base_observations(
            ctx.base, ctx.task, ctx.data.instruction, list(ctx.data.obs), self.config.distill.closed_loop_episodes,
            ctx.run_dir / "closed_loop_observations.safetensors"))
        return with_observations(ctx.data, extra)

    def _trajectories(self, ctx: RunContext, data: DemoData) -> dict:
        # Under torchrun rank 0 rolls the base out and caches the trajectories; the other ranks read them.
        return writer_first(lambda: base_trajectories(ctx.base, data, ctx.run_dir / "base_trajectories.safetensors",
                                                      ctx.train.seed, rollouts=self.config.distill.rollouts))

    def _build_reference(self, ctx: RunContext) -> FlowPolicy:
        return build_proxy(ctx.proxy_specs(), ctx.base, ctx.proxy, "reference_proxy")

    def _reference(self, ctx: RunContext) -> FlowPolicy:
        # The base's trajectories are rolled out inside the loss's construction: a finished (or adopted) stage
        # never runs the base again.
        def loss(p: FlowPolicy):
            data = self._distill_data(ctx)
            return distillation_loss(p, data, self._trajectories(ctx, data), ctx.train.batch_size, ctx.augment,
                                     self.config.distill)

        return train_policy_stage(ctx, self.reference_stage, lambda: self._build_reference(ctx), loss)

    def _task_init(self, ctx: RunContext, reference: FlowPolicy) -> FlowPolicy:
        return copy_proxy(reference)

    def train(self, ctx: RunContext) -> None:
        recipe = self.config.task.check()  # before stage 1: a bad combination must not cost a reference first
        reference = self._reference(ctx)
        new_keys = new_sensor_keys(ctx.proxy_specs(), ctx.base.sensor_specs)
        train_policy_stage(ctx, TASK_STAGE, lambda: apply_recipe(self._task_init(ctx, reference), recipe, new_keys),
                           lambda p: anchored(flow_matching_loss(p, ctx.data, ctx.train.batch_size, ctx.normalizer,
                                                                 augmentation=ctx.augment), p, reference,
                                              recipe.anchor))

    def proxies(self, run_dir: Path, base: BasePolicy, checkpoint: int | None = None
                ) -> tuple[FlowPolicy, FlowPolicy]:
        """The trained task and reference proxies of a run, in eval mode, checked to act in `base`'s actions; with
        `checkpoint`, the task proxy as it was at that step of stage 2 (the reference is always the final one)."""
        task = load_proxy(Path(run_dir) / TASK_STAGE / "model", base, "task_proxy")
        if checkpoint is not None:
            load_snapshot(task, Path(run_dir) / TASK_STAGE, checkpoint)
        return task, load_proxy(Path(run_dir) / self.reference_stage / "model", base, "reference_proxy")

    def snapshot_steps(self, run_dir: Path) -> list[int]:
        return snapshot_steps(Path(run_dir) / TASK_STAGE)

    def load(self, run_dir: Path, base: BasePolicy, instruction: str,
             options: LoadOptions = LoadOptions()) -> ChunkPolicy:
        return Steered(base, instruction, *self.proxies(run_dir, base, options.checkpoint), options.steering_strength,
                       device=options.device, schedule=options.steering_schedule)

    def trainable_parameters(self, run_dir: Path) -> dict[str, int]:
        return flow_policy_parameters(run_dir, self.stages)


@METHODS.register("pps")
class PPS(_PPSFamily):
    """PPS: on-policy reference distillation, task proxy fine-tuned from it, v_base + gamma (v_task - v_ref)."""

    diagnostics = (TASK_PROXY,)
    velocity_fields = ("task", "ref")
    reports_flops = True

    def load_diagnostic(self, name: str, run_dir: Path, base: BasePolicy, instruction: str,
                        options: LoadOptions = LoadOptions()) -> ChunkPolicy:
        if name != TASK_PROXY:
            return super().load_diagnostic(name, run_dir, base, instruction, options)
        alone = ProxyAlone.load(Path(run_dir) / TASK_STAGE / "model", policy_device(base, options.device), base.bf16)
        if options.checkpoint is not None:
            load_snapshot(alone.policy, Path(run_dir) / TASK_STAGE, options.checkpoint)
        return alone

    @torch.no_grad()
    def load_velocity_fields(self, run_dir: Path, base: BasePolicy, instruction: str,
                             obs: Mapping[str, np.ndarray]) -> dict[str, VelocityFn]:
        task, reference = self.proxies(run_dir, base)
        return {"task": proxy_fn(task, obs), "ref": proxy_fn(reference, obs)}


@METHODS.register("pps-no-ref")
class PPSNoRef(_PPSFamily):
    """Ablation: the base's own velocity in place of v_ref (v_base + gamma (v_task - v_base))."""

    shares_run_with = "pps"  # PPS's training; only the inference differs

    def load(self, run_dir: Path, base: BasePolicy, instruction: str,
             options: LoadOptions = LoadOptions()) -> ChunkPolicy:
        return Steered(base, instruction, self.proxies(run_dir, base, options.checkpoint)[0], None,
                       options.steering_strength, device=options.device, schedule=options.steering_schedule)


@METHODS.register("pps-no-vel")
class PPSNoVel(_PPSFamily):
    """Ablation: the reference fit to the base's clean predicted actions by flow matching, not to its velocities."""

    reference_stage = "reference_no_vel"

    def _reference(self, ctx: RunContext) -> FlowPolicy:
        def loss(p: FlowPolicy):
            data = self._distill_data(ctx)
            return flow_matching_loss(p, data, ctx.train.batch_size, ctx.normalizer,
                                      targets=self._trajectories(ctx, data)["actions"], augmentation=ctx.augment)

        return train_policy_stage(ctx, self.reference_stage, lambda: self._build_reference(ctx), loss)


@METHODS.register("pps-no-tune")
class PPSNoTune(_PPSFamily):
    """Ablation: the task proxy trained from scratch instead of from the reference."""

    # Its reference is PPS's (same stage code, inputs and seed); the bench copies PPS's instead of training it
    # again, which saves one 20,000-step stage per task.
    adopts_stages = {"reference": "pps"}

    def _task_init(self, ctx: RunContext, reference: FlowPolicy) -> FlowPolicy:
        return build_proxy(ctx.proxy_specs(), ctx.base, ctx.proxy, "task_proxy")
