"""The LoRA-MM baseline (paper App. "Cross-modality Steering"; docs/design.md section 1).

Trainable budget: one PPS proxy's (`build_proxy(ctx.proxy_specs(), ctx.base, ctx.proxy)`), paper Sec. 5 ("the
same trainable-parameter budget as PPS"). The new-modality encoder is the proxy's encoder for that sensor (width
`ctx.proxy.token_dim`, projected to the base's token width); the LoRA rank is then the one whose adapters fill the
rest of the budget most closely. The base checkpoint is read, never written; the run directory holds the adapters,
the new encoder, the base's path and the SHA-256 of its weights file (checked on load).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np
import torch

from ppsmm.provenance import file_sha256
from ppsmm.bases.interface import BasePolicy
from ppsmm.checkpoint import CheckpointError, load_state, read_json, save_tensors
from ppsmm.fusion import resolve_encoder_name, to_tensors
from ppsmm.methods.common import LoadOptions, Method, RunContext, VelocityFn
from ppsmm.methods.lora_mm.policy import LoRAMMAlone, LoRAMMPolicy, lora_mm_loss
from ppsmm.methods.shared import build_proxy, train_stage
from ppsmm.methods.run_record import STAGE_CONFIG, finished_stage
from ppsmm.models.flow_policy import ActionNormalizer
from ppsmm.policies import ChunkPolicy, policy_device
from ppsmm.policy_io import load_policy
from ppsmm.registry import METHODS
from ppsmm.train_checkpoint import load_snapshot, snapshot_steps
from ppsmm.specs import SensorSpec, SpecError, modality_of

STAGE, WEIGHTS, FORMAT = "lora_mm", "adapters.safetensors", "ppsmm.lora_mm.v2"
READS = ("ppsmm.lora_mm.v1", FORMAT)  # v1: the encoders' conv adapters saved by peft (renamed on load, lora.py)


@dataclass(frozen=True)
class LoRAMMConfig:
    """Attributes: rank (None: matched to the budget), alpha (None: = rank, scale 1), encoder_width (None: the
    proxy's token_dim), new_keys (observation keys wired into the base; empty: every task sensor the base does not
    read and the proxy config can encode), adapt_encoders (True: adapters in the base's observation encoders too,
    the recorded bench's LoRA-MM; False: in its transformer layers only, the base's encoders frozen, as openpi's
    LoRA fine-tuning of pi0 leaves the vision tower frozen: no gradient through the RGB convolutions, the rank
    matched to the budget again over the fewer layers, so higher; measured on Phone 1.08x cheaper a step for
    LoRA-MM, results/perf)."""

    rank: int | None = None
    alpha: float | None = None
    encoder_width: int | None = None
    new_keys: tuple[str, ...] = ()
    adapt_encoders: bool = True


def base_path(base: BasePolicy) -> Path:
    path = getattr(base, "path", None)
    if path is None or not (Path(path) / "model.safetensors").is_file():
        raise SpecError(f"lora-mm: needs the base's weights (a local base checkpoint), got {type(base).__name__} "
                        f"with path {path!r}")
    return Path(path).resolve()


def new_modality_specs(ctx: RunContext, new_keys: tuple[str, ...] = ()) -> dict[str, SensorSpec]:
    """The task's sensors the base does not read and the proxy config can encode (`new_keys` if given)."""
    specs = ctx.proxy_specs()
    keys = list(new_keys) or [k for k in sorted(specs) if k not in ctx.base.sensor_specs
                                    and resolve_encoder_name(k, ctx.proxy.encoders) is not None]
    if not keys:
        raise SpecError(f"lora-mm: expected an extra sensor beyond the base's {sorted(ctx.base.sensor_specs)}, "
                        f"got task sensors {sorted(specs)}")
    return {k: specs[k] for k in keys}


class _Builder:
    """Builds LoRA-MM policies for one run from a fresh copy of the base checkpoint each time."""

    def __init__(self, path: Path, new_specs: dict[str, SensorSpec], encoders: dict[str, str], width: int,
                 encoder_kwargs: dict[str, dict] | None = None, adapt_encoders: bool = True):
        self.path, self.new_specs, self.encoders, self.width = path, new_specs, encoders, width
        self.adapt_encoders = bool(adapt_encoders)
        # only the new sensors' options: the base's own encoders are the base checkpoint's
        self.encoder_kwargs = {k: dict(v) for k, v in (encoder_kwargs or {}).items()
                               if any(k in (key, modality_of(key)) for key in new_specs)}

    def __call__(self, rank: int, alpha: float | None = None) -> LoRAMMPolicy:
        return LoRAMMPolicy(load_policy(self.path)[0], self.new_specs, self.encoders, self.width, rank, alpha,
                            self.encoder_kwargs, self.adapt_encoders)

    def matched_rank(self, budget: int) -> int:
        """The rank whose adapters plus the new encoder come closest to `budget` (adapters are linear in r)."""
        counts = self(1).trainable_counts()
        return max(1, round((budget - counts["new_encoder"]) / counts["adapters"]))


@METHODS.register("lora-mm")
class LoRAMM(Method):
    """LoRA-MM: LoRA in the base's encoders and transformer + a new-modality encoder, end to end, on a proxy's budget."""

    loads_snapshots = True
    reports_flops = True
    stages = (STAGE,)

    Config = LoRAMMConfig

    def new_specs(self, ctx: RunContext) -> dict[str, SensorSpec]:
        return new_modality_specs(ctx, tuple(self.config.new_keys))

    def builder(self, ctx: RunContext) -> _Builder:
        return _Builder(base_path(ctx.base), self.new_specs(ctx), dict(ctx.proxy.encoders),
                        self.config.encoder_width or ctx.proxy.token_dim, dict(ctx.proxy.encoder_kwargs or {}),
                        self.config.adapt_encoders)

    def train(self, ctx: RunContext) -> None:
        if finished_stage(ctx.run_dir / STAGE / "model"):
            return
        build = self.builder(ctx)
        budget = build_proxy(ctx.proxy_specs(), ctx.base, ctx.proxy, "budget").trainable_parameters()
        rank = self.config.rank or build.matched_rank(budget)
        normalizer = ctx.normalizer
        record = {"format": FORMAT, "base_path": str(build.path),
                  "base_sha256": ctx.base.fingerprint(), "rank": rank,
                  "alpha": self.config.alpha, "encoder_width": build.width, "encoders": build.encoders,
                  "encoder_kwargs": build.encoder_kwargs, "adapt_encoders": build.adapt_encoders,
                  "new_specs": {k: s.to_dict() for k, s in build.new_specs.items()},
                  "action_mean": normalizer.mean.tolist(), "action_std": normalizer.std.tolist(),
                  "proxy_budget": budget}

        def save(model_dir: Path, policy: LoRAMMPolicy) -> dict:
            save_tensors(model_dir / WEIGHTS, policy.state_dict())  # adapters + new encoder only
            return {**record, "trainable": policy.trainable_counts()}

        train_stage(ctx, STAGE, lambda: build(rank, self.config.alpha),
                    lambda p: lora_mm_loss(p, ctx.data, ctx.train.batch_size, normalizer, ctx.augment), save)

    def load(self, run_dir: Path, base: BasePolicy, instruction: str,
             options: LoadOptions = LoadOptions()) -> ChunkPolicy:
        policy, cfg = load_lora_mm(Path(run_dir) / STAGE / "model")
        if options.checkpoint is not None:  # a snapshot holds what the stage saves: the adapters and the encoder
            load_snapshot(policy, Path(run_dir) / STAGE, options.checkpoint)
        return LoRAMMAlone(policy, instruction, saved_normalizer(cfg), bf16=base.bf16,
                           device=policy_device(base, options.device))

    def snapshot_steps(self, run_dir: Path) -> list[int]:
        return snapshot_steps(Path(run_dir) / STAGE)

    def trainable_parameters(self, run_dir: Path) -> dict[str, int]:
        """Adapters plus the new-modality encoder, as recorded when the stage was saved."""
        config = Path(run_dir) / STAGE / "model" / STAGE_CONFIG
        return {STAGE: int(read_json(config)["trainable"]["total"])} if config.exists() else {}


@METHODS.register("lora")
class LoRATuned(LoRAMM):
    """LoRA fine-tuning of the base on the demos with its own sensors only (the "tuned" base of the alignment study)."""

    velocity_fields = ("tuned",)
    reports_flops = False  # an analysis baseline of the alignment study, not a method of the comparison

    def new_specs(self, ctx: RunContext) -> dict[str, SensorSpec]:
        return {}

    @torch.no_grad()
    def load_velocity_fields(self, run_dir: Path, base: BasePolicy, instruction: str,
                             obs: Mapping[str, np.ndarray]) -> dict[str, VelocityFn]:
        """The tuned base's velocity at fixed observations (float32: this is analysis, not inference)."""
        tuned = load_lora_mm(Path(run_dir) / STAGE / "model")[0]
        cond = tuned.condition(to_tensors(obs, keys=tuned.obs_keys), [instruction] * next(iter(obs.values())).shape[0])
        return {"tuned": lambda x, k: tuned.velocity(x, k, cond).float()}


def saved_normalizer(cfg: Mapping) -> ActionNormalizer:
    return ActionNormalizer(torch.tensor(cfg["action_mean"]), torch.tensor(cfg["action_std"]))


def load_lora_mm(model_dir: Path) -> tuple[LoRAMMPolicy, dict]:
    """Rebuild from the recorded base checkpoint (its SHA-256 must match) plus the saved adapters and encoder."""
    cfg = read_json(model_dir / STAGE_CONFIG)
    if cfg.get("format") not in READS:
        raise CheckpointError(f"{model_dir / STAGE_CONFIG}: format must be one of {list(READS)}, "
                              f"got {cfg.get('format')!r}")
    path = Path(cfg["base_path"])
    digest = file_sha256(path / "model.safetensors")
    if digest != cfg["base_sha256"]:
        raise CheckpointError(f"{path / 'model.safetensors'}: sha256 must be {cfg['base_sha256']} (the base this "
                              f"LoRA-MM run was trained on), got {digest}")
    specs = {k: SensorSpec.from_dict(d) for k, d in cfg["new_specs"].items()}
    # runs recorded before the new encoders took the proxy's options have none (`encoder_kwargs` absent)
    policy = _Builder(path, specs, cfg["encoders"], cfg["encoder_width"], cfg.get("encoder_kwargs"),
                      cfg.get("adapt_encoders", True))(cfg["rank"], cfg["alpha"])
    load_state(policy, model_dir / WEIGHTS)
    return policy.eval(), cfg
