"""The Specialist baseline (paper Sec. 5): the proxy architecture with the extra modality, trained from scratch
on the demos by flow matching and sampled on its own."""
from __future__ import annotations

from pathlib import Path


from ppsmm.bases.interface import BasePolicy
from ppsmm.methods.common import LoadOptions, Method, RunContext
from ppsmm.methods.shared import (ProxyAlone, build_proxy, flow_matching_loss, flow_policy_parameters,
                                  train_policy_stage)
from ppsmm.policies import ChunkPolicy, policy_device
from ppsmm.registry import METHODS
from ppsmm.train_checkpoint import load_snapshot, snapshot_steps

STAGE = "specialist"


@METHODS.register("specialist")
class Specialist(Method):
    """Specialist: the proxy architecture with the extra modality, trained from scratch on the demos, alone."""

    loads_snapshots = True
    stages = (STAGE,)

    def train(self, ctx: RunContext) -> None:
        train_policy_stage(ctx, STAGE, lambda: build_proxy(ctx.proxy_specs(), ctx.base, ctx.proxy, "specialist"),
                           lambda p: flow_matching_loss(p, ctx.data, ctx.train.batch_size, ctx.normalizer,
                                                        augmentation=ctx.augment))

    def load(self, run_dir: Path, base: BasePolicy, instruction: str,
             options: LoadOptions = LoadOptions()) -> ChunkPolicy:
        policy = ProxyAlone.load(Path(run_dir) / STAGE / "model", policy_device(base, options.device), base.bf16)
        if options.checkpoint is not None:
            load_snapshot(policy.policy, Path(run_dir) / STAGE, options.checkpoint)
        return policy

    def snapshot_steps(self, run_dir: Path) -> list[int]:
        return snapshot_steps(Path(run_dir) / STAGE)

    def trainable_parameters(self, run_dir: Path) -> dict[str, int]:
        return flow_policy_parameters(run_dir, (STAGE,))
