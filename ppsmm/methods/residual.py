"""The Residual baseline (paper Sec. 5; DESIGN.md section 1); the model is in `ppsmm.baselines.residual_policy`."""
from __future__ import annotations

from pathlib import Path

from ppsmm.baselines.base_chunks import base_chunks
from ppsmm.baselines.residual_policy import ResidualOnBase, ResidualPolicy, residual_loss
from ppsmm.baselines.stage import stage_done, train_stage
from ppsmm.bases.interface import BasePolicy
from ppsmm.checkpoint import load_state, save_tensors
from ppsmm.methods.common import Method, RunContext, proxy_mean_std
from ppsmm.policies import ChunkPolicy
from ppsmm.policy_io import load_policy, policy_config_json
from ppsmm.pps.proxy import build_proxy
from ppsmm.registry import METHODS

STAGE = "residual"
CHUNK_ENCODER = "chunk_encoder.safetensors"


def save_residual(model_dir: Path, policy: ResidualPolicy, ctx: RunContext) -> dict:
    """The proxy as a FlowPolicy checkpoint (`model.safetensors` + the config) and the action encoder beside it."""
    save_tensors(model_dir / "model.safetensors", policy.proxy.state_dict())
    save_tensors(model_dir / CHUNK_ENCODER, policy.chunk_encoder.state_dict())
    return policy_config_json(policy.proxy, ctx.normalizer, {"method": "residual"})


def load_residual(model_dir: Path) -> ResidualPolicy:
    policy = ResidualPolicy(load_policy(model_dir)[0])
    load_state(policy.chunk_encoder, model_dir / CHUNK_ENCODER)
    return policy.eval()


@METHODS.register("residual")
class Residual(Method):
    """Residual: the proxy architecture plus an encoder of the base's chunk, correcting that chunk (flow from it).

    Same data, steps and batch size as one PPS stage (ctx.train). The base's chunks on the demo frames come from
    its own sampler with a fixed noise seed (`ctx.train.seed`), cached in `run_dir/base_chunks.safetensors`.
    """

    def build(self, ctx: RunContext) -> ResidualPolicy:
        return ResidualPolicy(build_proxy(ctx.proxy_specs(), ctx.base, ctx.proxy, "residual"))

    def train(self, ctx: RunContext) -> None:
        if stage_done(ctx.run_dir / STAGE / "model"):
            return
        chunks = base_chunks(ctx.base, ctx.data, ctx.run_dir / "base_chunks.safetensors", ctx.train.seed)
        policy = self.build(ctx)
        mean, std = proxy_mean_std(ctx.base)
        train_stage(ctx, STAGE, policy, residual_loss(policy, ctx.data, chunks, ctx.train.batch_size, mean, std),
                    lambda d: save_residual(d, policy, ctx))

    def load(self, run_dir: Path, base: BasePolicy, instruction: str, gamma: float) -> ChunkPolicy:
        return ResidualOnBase(base, instruction, load_residual(Path(run_dir) / STAGE / "model"))
