"""The base alone and the Specialist baseline."""
from __future__ import annotations

from pathlib import Path

from ppsmm.bases.interface import BasePolicy
from ppsmm.methods.common import Method, RunContext, proxy_mean_std, run_stage
from ppsmm.policies import BaseAlone, ChunkPolicy, ProxyAlone
from ppsmm.policy_io import load_policy
from ppsmm.pps.proxy import build_proxy
from ppsmm.pps.stages import flow_matching_loss
from ppsmm.registry import METHODS


@METHODS.register("base")
class Base(Method):
    """The frozen RGB-only base alone, with its own sampler (no training)."""

    needs_training = False

    def train(self, ctx: RunContext) -> None:
        return None

    def load(self, run_dir: Path, base: BasePolicy, instruction: str, gamma: float) -> ChunkPolicy:
        return BaseAlone(base, instruction)


@METHODS.register("specialist")
class Specialist(Method):
    """Specialist: the proxy architecture with the extra modality, trained from scratch on the demos, alone."""

    def train(self, ctx: RunContext) -> None:
        mean, std = proxy_mean_std(ctx.base)
        run_stage(ctx, "specialist", lambda: build_proxy(ctx.proxy_specs(), ctx.base, ctx.proxy, "specialist"),
                  lambda p: flow_matching_loss(p, ctx.data, ctx.train.batch_size, mean, std))

    def load(self, run_dir: Path, base: BasePolicy, instruction: str, gamma: float) -> ChunkPolicy:
        policy = load_policy(run_dir / "specialist" / "model")[0]
        return ProxyAlone(policy, *proxy_mean_std(base))
