"""A short, resumable training loop around a pure `loss_fn(step, generator) -> (loss, info)`.

Its directory on disk (checkpoint, snapshots) is `ppsmm.train_checkpoint`'s. A snapshot step is checkpointed too,
right after its snapshot: a resume that falls back to an earlier checkpoint drops the later snapshots and writes
them again. Each step's randomness comes from a generator seeded by (seed, step), so a resumed run draws the same
batches an uninterrupted one would.
"""
from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import random
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch
from tqdm import tqdm

from ppsmm import distributed
from ppsmm.curves import Curves, OpenCurves
from ppsmm.flops import StepFlops
from ppsmm.machine import describe, host
from ppsmm.precision import autocast, module_device
from ppsmm.provenance import KEYED_WHEN_SET
from ppsmm.train_clock import TrainClock
from ppsmm.train_checkpoint import (MANIFEST, checkpoint_training, prune_snapshots, resume_training,
                                    write_snapshot)

LossFn = Callable[[int, torch.Generator], tuple[torch.Tensor, dict[str, float]]]


@dataclass(frozen=True)
class TrainConfig:
    """Attributes: steps, batch_size, lr, weight_decay, warmup (steps of linear LR warm-up, then cosine decay to
    10%), grad_clip, checkpoint_every, log_every, seed, bf16 (autocast; default fp32, the command's `--precision`
    sets it: `auto` is bf16 only where the CPU computes it natively, emulated bf16 being ~8x slower than fp32),
    stage_lr, snapshot_steps.

    stage_lr: stage name -> peak learning rate of that stage, in place of `lr` (`--set train.stage_lr.task=9e-4`).
        The rule: a stage trained by `ppsmm.methods.shared.train_stage` (or DSRL's loop) named in `stage_lr` uses
        that value, every other stage uses `lr`. Stage names: PPS and its ablations `reference` /
        `reference_no_vel` (stage 1) and `task` (stage 2, also `pps-no-tune`'s from-scratch task proxy);
        `specialist`; `residual`; `lora_mm` (LoRA-MM and the plain `lora` method); `dsrl`. Default
        `{"task": 9e-4}`: measured on Phone at 1,000 steps, PPS's task proxy picks the ringing phone in 95% of its
        lifts at 9e-4 against 85% at 3e-4, while the Specialist does better at 3e-4 (48% against 38% at 9e-4),
        hence `lr = 3e-4` for every other stage.
    snapshot_steps: steps after which `train` keeps a snapshot of the weights (`snapshots/`, see the module
        docstring); steps beyond `steps` are ignored. Part of a run's key: a resumed run must not miss one.
    count_flops: count the FLOPs of the first step `train` runs (`ppsmm.flops`) into its progress and the stage's
        config (`flops_per_step`). Off by default: under the counting mode some kernels take another path, so
        a counted step is not bit-identical to an uncounted one; the bench counts in throwaway one-step runs.
    """

    steps: int = 2000
    batch_size: int = 64
    lr: float = 3e-4
    weight_decay: float = 1e-4
    warmup: int = 100
    grad_clip: float = 1.0
    checkpoint_every: int = 250
    log_every: int = 25
    seed: int = 0
    bf16: bool = False  # fp32 unless asked (`--precision`, `train.bf16`): the same weights on every CPU
    stage_lr: Mapping[str, float] = field(default_factory=lambda: dict(DEFAULT_STAGE_LR))
    snapshot_steps: tuple[int, ...] = ()
    count_flops: bool = field(default=False, metadata={KEYED_WHEN_SET: True})

    def __post_init__(self) -> None:
        for name, lo in _INT_FIELDS.items():
            value = getattr(self, name)
            if type(value) is not int or value < lo or (name == "seed" and value > MAX_SEED):
                top = f" and <= {MAX_SEED}" if name == "seed" else ""
                raise ValueError(f"train.{name}: expected an integer >= {lo}{top}, got {value!r}")
        for name, positive in _FLOAT_FIELDS.items():
            _check_number(f"train.{name}", getattr(self, name), positive)
        for name in ("bf16", "count_flops"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"train.{name}: expected true/false, got {getattr(self, name)!r}")
        if not isinstance(self.stage_lr, Mapping):
            raise ValueError(f"train.stage_lr: expected a mapping of stage name -> learning rate, got "
                             f"{self.stage_lr!r}")
        for stage, value in self.stage_lr.items():
            if not isinstance(stage, str) or not stage:
                raise ValueError(f"train.stage_lr: expected stage names as keys, got {stage!r}")
            _check_number(f"train.stage_lr.{stage}", value, positive=True)
        if not isinstance(self.snapshot_steps, tuple) or any(type(s) is not int or s < 1
                                                              for s in self.snapshot_steps):
            raise ValueError(f"train.snapshot_steps: expected a tuple of integers >= 1, got {self.snapshot_steps!r}")

    def lr_for(self, stage: str) -> float:
        """The peak learning rate of stage `stage`: `stage_lr[stage]` if given, else `lr`."""
        return float(self.stage_lr.get(stage, self.lr))

    def for_stage(self, stage: str) -> "TrainConfig":
        """This config with `lr` set to the stage's learning rate (what `train` is given for that stage)."""
        return replace(self, lr=self.lr_for(stage))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: `from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg`."""
        return {**dataclasses.asdict(self), "stage_lr": dict(self.stage_lr),
                "snapshot_steps": list(self.snapshot_steps)}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "TrainConfig":
        """The inverse of `to_dict`; an unknown key is a clear error naming the known ones."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"train: unknown keys {unknown}; expected some of {sorted(known)}")
        values = dict(d)
        if "snapshot_steps" in values and isinstance(values["snapshot_steps"], list):
            values["snapshot_steps"] = tuple(values["snapshot_steps"])
        return cls(**values)


def _check_number(name: str, value: Any, positive: bool) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or value < 0 or (positive and value == 0):
        raise ValueError(f"{name}: expected a finite number {'> 0' if positive else '>= 0'}, got {value!r}")


# PPS's stage 2 at 9e-4 (see TrainConfig.stage_lr for the measurement); each config gets its own copy.
DEFAULT_STAGE_LR: Mapping[str, float] = {"task": 9e-4}
MAX_SEED = 2**32 - 1  # numpy's seed range; torch takes more
_INT_FIELDS = {"steps": 1, "batch_size": 1, "warmup": 0, "checkpoint_every": 1, "log_every": 1, "seed": 0}
_FLOAT_FIELDS = {"lr": True, "weight_decay": False, "grad_clip": True}  # name -> must be > 0


def seed_everything(seed: int, stage: str | None = None) -> None:
    """Seed every global generator a run may draw from (weights init, sampling, augmentation). With `stage`, a
    seed of its own for that stage: a stage built after a resume (its predecessors loaded, not built) then draws
    the same initial weights as in an uninterrupted run."""
    if stage is not None:
        seed = int.from_bytes(hashlib.sha256(f"{seed}/{stage}".encode()).digest()[:4], "little")
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def step_generator(seed: int, step: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed * 1_000_003 + step)


def _lr_at(step: int, cfg: TrainConfig) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    progress = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


def make_optimizer(params: list[torch.nn.Parameter], lr: float, weight_decay: float) -> torch.optim.AdamW:
    """AdamW, fused into one kernel per step where every parameter is a float32 CPU or CUDA tensor: the
    parameter-by-parameter update took 2.2 ms per step for a Phone proxy's 80 tensors (0.9 M values) on one AVX2
    core, the fused one 0.6 ms (`python -m ppsmm.benchmarks.train_step`); the same update up to rounding."""
    fused = bool(params) and all(p.dtype == torch.float32 and p.device.type in ("cpu", "cuda") for p in params)
    return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, fused=fused or None)


def train(model: torch.nn.Module, loss_fn: LossFn, cfg: TrainConfig, out_dir: Path, desc: str = "train",
          curves: OpenCurves | None = None) -> dict:
    """Run (or resume) `cfg.steps` AdamW steps on the trainable parameters of `model`.

    Writes `out_dir/{weights,optimizer}-<step>.safetensors`, `progress.json`, the snapshots of
    `cfg.snapshot_steps` under `out_dir/snapshots/`, and appends to `losses.jsonl` a row every `cfg.log_every`
    steps and at the last: `{"step", "loss", "lr", "grad_norm", **info}` (loss and gradient norm, before clipping,
    averaged over the steps since the previous row; lr of the row's step; `info`: the loss function's extras).
    `curves` (`ppsmm.curves`): opened at the step training starts from, it gets the same rows. Returns
    `{"step", "steps", "seconds", "paused_seconds", "final_loss", "machines"}` (`seconds`: wall time of the steps,
    stretches the process was stopped left out and counted in `paused_seconds`, `ppsmm.train_clock`; `machines`:
    `{machine line: {"steps", "seconds"}}`, where the steps ran: a run resumed elsewhere has wall time from two
    machines); a run that already finished returns at once.

    Inside a process group (`ppsmm.distributed`, e.g. under torchrun) every rank calls this with the same
    arguments: gradients are averaged over the ranks each step and only rank 0 writes; alone, nothing changes.
    """
    out_dir = Path(out_dir)
    world = distributed.current()
    writer = world is None or world.is_writer
    if writer:
        out_dir.mkdir(parents=True, exist_ok=True)
    distributed.barrier()  # every rank sees the checkpoint the previous stage (or run) left
    params = [p for p in model.parameters() if p.requires_grad]
    opt = make_optimizer(params, cfg.lr, cfg.weight_decay)
    progress = {"step": 0, "seconds": 0.0, "final_loss": float("nan")}
    if (out_dir / MANIFEST).exists():
        progress = resume_training(model, opt, params, out_dir, tidy=writer)
    if writer:
        prune_snapshots(out_dir, progress["step"])
    if world is not None:
        distributed.broadcast_parameters(model)
    snapshots = {s for s in cfg.snapshot_steps if s <= cfg.steps}
    model.train()
    bar = tqdm(range(progress["step"], cfg.steps), desc=desc, initial=progress["step"], total=cfg.steps,
               dynamic_ncols=True, leave=False, disable=not writer)
    clock, running = TrainClock(progress["seconds"], progress.get("paused_seconds", 0.0)), []
    here = _MachineShare(progress)
    log = (out_dir / "losses.jsonl").open("a") if writer else None
    sink = curves(progress["step"]) if curves is not None and writer and progress["step"] < cfg.steps else None
    norms: list[float] = []
    device, counter = module_device(model), StepFlops()
    for step in bar:
        for group in opt.param_groups:
            group["lr"] = _lr_at(step, cfg)
        distributed.reset_shard_count()
        # With `cfg.count_flops`, the first step this process runs is counted (`ppsmm.flops`).
        counting = (counter.counting() if cfg.count_flops and "flops_per_step" not in progress
                    else contextlib.nullcontext())
        with counting:
            with autocast(device, cfg.bf16):
                loss, info = loss_fn(step, step_generator(cfg.seed, step))
            opt.zero_grad(set_to_none=True)
            loss.backward()
        if "flops_per_step" not in progress and counter.total is not None:  # all ranks' shards: the global batch
            progress["flops_per_step"] = counter.total * (1 if world is None else world.size)
        if world is None:
            running.append(loss.item())
        else:
            if step == progress["step"]:
                distributed.check_sharded(world)
            running.append(distributed.average_gradients(params, loss))
        norms.append(float(torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)))  # the norm before clipping
        check_finite_step(running[-1], norms[-1], step + 1, progress["step"], out_dir)
        opt.step()
        if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.steps:
            mean = sum(running) / len(running)
            row = {"step": step + 1, "loss": mean, "lr": _lr_at(step, cfg), "grad_norm": sum(norms) / len(norms),
                   **info}
            running, norms = [], []
            bar.set_postfix(loss=f"{mean:.4f}")
            if log is not None:
                _log_row(log, sink, row)
            progress["final_loss"] = mean
        if step + 1 in snapshots and writer:  # before the checkpoint of the same step: a kill redoes both
            write_snapshot(model, step + 1, out_dir)
        clock.tick()
        if (step + 1) % cfg.checkpoint_every == 0 or step + 1 == cfg.steps or step + 1 in snapshots:
            # steps, recent: for `ppsmm bench --status` (how far, and how fast since the last checkpoint)
            recent = {"steps": step + 1 - progress["step"], "seconds": round(clock.seconds - progress["seconds"], 2)}
            progress.update(step=step + 1, steps=cfg.steps, seconds=clock.seconds, recent=recent,
                            paused_seconds=round(clock.paused, 1), machines=here.count(step + 1, clock.seconds))
            if writer:
                checkpoint_training(model, opt, params, progress, out_dir)
    if log is not None:
        log.close()
    if sink is not None:
        sink.close()
    distributed.barrier()  # the final checkpoint exists before any rank moves on
    model.eval()
    return progress


def _log_row(log: Any, sink: Curves | None, row: dict[str, Any]) -> None:
    """One logged row into `losses.jsonl` (flushed: a killed stage keeps every row it logged) and the curves."""
    log.write(json.dumps(row) + "\n")
    log.flush()
    if sink is not None:
        sink.write(row)


def check_batch_fits(batch_size: int, frame_bytes: int, available: int | None) -> None:
    """Refuse, before any folder is written, a batch whose observations alone (float32, one copy) exceed the
    memory available: a step needs several times that, so such a run would fail minutes in with a MemoryError (a
    batch of 1e8 asked for 2.3 TiB). `frame_bytes`: one frame's observations as float32."""
    need = batch_size * frame_bytes
    if available is not None and need > available:
        raise ValueError(f"train.batch_size: {batch_size} frames of {frame_bytes:,} bytes need {need / 2**30:,.1f} "
                         f"GiB for one batch of observations alone; this machine has {available / 2**30:,.1f} GiB "
                         f"available (expected a batch of at most {max(available // max(frame_bytes, 1), 1):,})")


class NonFiniteLoss(ValueError):
    """A training step whose loss or gradient is not finite: the stage stops before the optimiser applies it."""


def check_finite_step(loss: float, grad_norm: float, step: int, last_checkpoint: int, out_dir: Path) -> None:
    """Stop a stage at its first non-finite loss or gradient norm, before its weights take the step: its last
    checkpoint (`last_checkpoint`, 0: none yet) stays the last good state. One NaN action in a dataset would
    otherwise train a run whose weights are largely NaN and record it as done."""
    if math.isfinite(loss) and math.isfinite(grad_norm):
        return
    kept = f"its checkpoint of step {last_checkpoint} is kept" if last_checkpoint else "no checkpoint was written yet"
    raise NonFiniteLoss(f"{out_dir}: training stopped at step {step}: loss {loss!r}, gradient norm {grad_norm!r} "
                        f"(expected finite numbers); {kept}. Check the dataset for non-finite or huge actions or "
                        f"observations, or lower train.lr")


class _MachineShare:
    """The steps and seconds of a training loop per machine: what the checkpoint resumed from, plus this process's
    (its `TrainClock` seconds since the resume)."""

    def __init__(self, progress: Mapping[str, Any]):
        self.name, self.step, self.seconds = describe(host()), progress["step"], progress["seconds"]
        self.before = dict(progress.get("machines") or {})
        self.mine = dict(self.before.get(self.name, {"steps": 0, "seconds": 0.0}))

    def count(self, step: int, seconds: float) -> dict[str, dict[str, float]]:
        return {**self.before, self.name: {"steps": self.mine["steps"] + step - self.step,
                                           "seconds": round(self.mine["seconds"] + seconds - self.seconds, 1)}}
