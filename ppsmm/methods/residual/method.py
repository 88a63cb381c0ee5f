"""The Residual baseline (paper Sec. 5; docs/design.md section 1); its networks, loss and policy are in `policy`."""
from __future__ import annotations

from pathlib import Path


from ppsmm.bases.interface import BasePolicy
from ppsmm.checkpoint import load_state, save_tensors
from ppsmm.distributed import writer_first
from ppsmm.methods.common import LoadOptions, Method, RunContext
from ppsmm.methods.residual.base_chunks import base_chunks
from ppsmm.methods.residual.policy import ResidualOnBase, ResidualPolicy, residual_loss
from ppsmm.methods.shared import build_proxy, load_proxy, train_stage
from ppsmm.methods.run_record import finished_stage, stage_done
from ppsmm.policies import ChunkPolicy
from ppsmm.policy_io import load_policy, policy_config_json, save_policy_weights
from ppsmm.registry import METHODS
from ppsmm.train_checkpoint import load_snapshot, snapshot_steps

STAGE = "residual"
CHUNK_ENCODER = "chunk_encoder.safetensors"


def save_residual(model_dir: Path, policy: ResidualPolicy, ctx: RunContext) -> dict:
    """The proxy as a FlowPolicy checkpoint (`model.safetensors` + the config) and the action encoder beside it."""
    save_policy_weights(model_dir, policy.proxy)
    save_tensors(model_dir / CHUNK_ENCODER, policy.chunk_encoder.state_dict())
    return policy_config_json(policy.proxy, ctx.normalizer, {"method": "residual"})


def load_residual(model_dir: Path, base: BasePolicy | None = None) -> ResidualPolicy:
    """The saved residual policy; with `base`, its saved normaliser must be that base's."""
    policy = ResidualPolicy(load_proxy(model_dir, base, "residual") if base is not None else load_policy(model_dir)[0])
    load_state(policy.chunk_encoder, model_dir / CHUNK_ENCODER)
    return policy.eval()


@METHODS.register("residual")
class Residual(Method):
    """Residual: the proxy architecture plus an encoder of the base's chunk, correcting that chunk (flow from it).

    Same data, steps and batch size as one PPS stage (ctx.train). The base's chunks on the demo frames come from
    its own sampler with a fixed noise seed (`ctx.train.seed`), cached in `run_dir/base_chunks.safetensors`.
    """

    loads_snapshots = True
    stages = (STAGE,)

    def build(self, ctx: RunContext) -> ResidualPolicy:
        return ResidualPolicy(build_proxy(ctx.proxy_specs(), ctx.base, ctx.proxy, "residual"))

    def train(self, ctx: RunContext) -> None:
        if finished_stage(ctx.run_dir / STAGE / "model"):
            return
        chunks = writer_first(lambda: base_chunks(ctx.base, ctx.data, ctx.run_dir / "base_chunks.safetensors",
                                                  ctx.train.seed))  # rank 0 computes, the others read
        train_stage(ctx, STAGE, lambda: self.build(ctx),
                    lambda p: residual_loss(p, ctx.data, chunks, ctx.train.batch_size, ctx.normalizer, ctx.augment),
                    lambda d, p: save_residual(d, p, ctx))

    def load(self, run_dir: Path, base: BasePolicy, instruction: str,
             options: LoadOptions = LoadOptions()) -> ChunkPolicy:
        policy = load_residual(Path(run_dir) / STAGE / "model", base)
        if options.checkpoint is not None:  # the snapshot holds the whole module trained: proxy and chunk encoder
            load_snapshot(policy, Path(run_dir) / STAGE, options.checkpoint)
        return ResidualOnBase(base, instruction, policy, device=options.device)

    def snapshot_steps(self, run_dir: Path) -> list[int]:
        return snapshot_steps(Path(run_dir) / STAGE)

    def trainable_parameters(self, run_dir: Path) -> dict[str, int]:
        """The proxy and the chunk encoder."""
        model_dir = Path(run_dir) / STAGE / "model"
        if not stage_done(model_dir):
            return {}
        return {STAGE: sum(p.numel() for p in load_residual(model_dir).parameters() if p.requires_grad)}
