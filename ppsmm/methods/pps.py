"""PPS and its three ablations (paper Sec. 4; DESIGN.md section 1)."""
from __future__ import annotations

from pathlib import Path

from ppsmm.bases.interface import BasePolicy
from ppsmm.methods.common import Method, RunContext, proxy_mean_std, run_stage
from ppsmm.policies import ChunkPolicy, Steered
from ppsmm.policy_io import load_policy
from ppsmm.pps.proxy import build_proxy, copy_proxy
from ppsmm.pps.stages import base_trajectories, distillation_loss, flow_matching_loss
from ppsmm.registry import METHODS


class _PPSFamily(Method):
    """Shared training: stage 1 (reference) then stage 2 (task proxy); subclasses change one piece."""

    reference_stage = "reference"

    def _trajectories(self, ctx: RunContext) -> dict:
        return base_trajectories(ctx.base, ctx.data, ctx.run_dir / "base_trajectories.safetensors", ctx.train.seed)

    def _reference(self, ctx: RunContext):
        traj = self._trajectories(ctx)
        return run_stage(ctx, self.reference_stage, lambda: build_proxy(ctx.proxy_specs(), ctx.base, ctx.proxy,
                                                                        "reference_proxy"),
                         lambda p: distillation_loss(p, ctx.data, traj, ctx.train.batch_size))

    def _task_init(self, ctx: RunContext, reference):
        return copy_proxy(reference)

    def train(self, ctx: RunContext) -> None:
        reference = self._reference(ctx)
        mean, std = proxy_mean_std(ctx.base)
        run_stage(ctx, "task", lambda: self._task_init(ctx, reference),
                  lambda p: flow_matching_loss(p, ctx.data, ctx.train.batch_size, mean, std))

    def load(self, run_dir: Path, base: BasePolicy, instruction: str, gamma: float) -> ChunkPolicy:
        task = load_policy(run_dir / "task" / "model")[0]
        reference = load_policy(run_dir / self.reference_stage / "model")[0]
        return Steered(base, instruction, task, reference, gamma)


@METHODS.register("pps")
class PPS(_PPSFamily):
    """PPS: on-policy reference distillation, task proxy fine-tuned from it, v_base + gamma (v_task - v_ref)."""


@METHODS.register("pps-no-ref")
class PPSNoRef(_PPSFamily):
    """Ablation: the base's own velocity in place of v_ref (v_base + gamma (v_task - v_base))."""

    def load(self, run_dir: Path, base: BasePolicy, instruction: str, gamma: float) -> ChunkPolicy:
        return Steered(base, instruction, load_policy(run_dir / "task" / "model")[0], None, gamma)


@METHODS.register("pps-no-vel")
class PPSNoVel(_PPSFamily):
    """Ablation: the reference fit to the base's clean predicted actions by flow matching, not to its velocities."""

    reference_stage = "reference_no_vel"

    def _reference(self, ctx: RunContext):
        traj = self._trajectories(ctx)
        mean, std = proxy_mean_std(ctx.base)
        return run_stage(ctx, self.reference_stage, lambda: build_proxy(ctx.proxy_specs(), ctx.base, ctx.proxy,
                                                                        "reference_proxy"),
                         lambda p: flow_matching_loss(p, ctx.data, ctx.train.batch_size, mean, std,
                                                      targets=traj["actions"]))


@METHODS.register("pps-no-tune")
class PPSNoTune(_PPSFamily):
    """Ablation: the task proxy trained from scratch instead of from the reference."""

    def _task_init(self, ctx: RunContext, reference):
        return build_proxy(ctx.proxy_specs(), ctx.base, ctx.proxy, "task_proxy")
