"""A short, resumable training loop around a pure `loss_fn(step, generator) -> (loss, info)`.

Resuming after `kill -9`: weights and AdamW moments are checkpointed as safetensors, each file named and tagged
with its step, and `progress.json`, the manifest naming every file of the checkpoint with its step and sha256, is
written last; older files are removed only after it. A kill therefore always leaves one complete checkpoint, and
files of different checkpoints side by side are detected on resume. Each step's randomness comes from a generator
seeded by (seed, step), so a resumed run draws the same batches an uninterrupted one would.
"""
from __future__ import annotations

import hashlib
import json
import math
import random
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
from tqdm import tqdm

from ppsmm.checkpoint import (CheckpointError, atomic_write_bytes, load_state, load_tensors, read_json,
                              save_tensors, tensor_metadata, write_json)
from ppsmm.precision import autocast
from ppsmm.provenance import file_sha256

LossFn = Callable[[int, torch.Generator], tuple[torch.Tensor, dict[str, float]]]


@dataclass(frozen=True)
class TrainConfig:
    """Attributes: steps, batch_size, lr, weight_decay, warmup (steps of linear LR warm-up, then cosine decay to
    10%), grad_clip, checkpoint_every, log_every, seed, bf16 (autocast on CPU)."""

    steps: int = 2000
    batch_size: int = 64
    lr: float = 3e-4
    weight_decay: float = 1e-4
    warmup: int = 100
    grad_clip: float = 1.0
    checkpoint_every: int = 250
    log_every: int = 25
    seed: int = 0
    bf16: bool = True

    def __post_init__(self) -> None:
        for name, lo in _INT_FIELDS.items():
            value = getattr(self, name)
            if type(value) is not int or value < lo or (name == "seed" and value > MAX_SEED):
                top = f" and <= {MAX_SEED}" if name == "seed" else ""
                raise ValueError(f"train.{name}: expected an integer >= {lo}{top}, got {value!r}")
        for name, positive in _FLOAT_FIELDS.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                    or value < 0 or (positive and value == 0):
                raise ValueError(f"train.{name}: expected a finite number {'> 0' if positive else '>= 0'}, "
                                 f"got {value!r}")
        if not isinstance(self.bf16, bool):
            raise ValueError(f"train.bf16: expected true/false, got {self.bf16!r}")


MAX_SEED = 2**32 - 1  # numpy's seed range; torch takes more
_INT_FIELDS = {"steps": 1, "batch_size": 1, "warmup": 0, "checkpoint_every": 1, "log_every": 1, "seed": 0}
_FLOAT_FIELDS = {"lr": True, "weight_decay": False, "grad_clip": True}  # name -> must be > 0
MANIFEST = "progress.json"


def seed_everything(seed: int, stage: str | None = None) -> None:
    """Seed every global generator a run may draw from (weights init, sampling, augmentation). With `stage`, a
    seed of its own for that stage: a stage built after a resume (its predecessors loaded, not built) then draws
    the same initial weights as in an uninterrupted run."""
    if stage is not None:
        seed = int.from_bytes(hashlib.sha256(f"{seed}/{stage}".encode()).digest()[:4], "little")
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


@dataclass(frozen=True)
class DistillConfig:
    """How stage 1 uses the base's trajectories (paper Sec. 4.3; the authors' public code for the choices).

    Attributes:
        rollouts: base rollouts per demo frame, each from fresh noise (the authors rerun the teacher every step).
        all_states: supervise every visited state of a rollout in one step, encoding its observation once
            (`batch // states` observations per step, so a step sees about `batch` states either way); False: one
            random state per sampled observation.
        drop_noise_state: leave out the first visited state, `k = 1` (pure noise), as the authors do.
    """

    rollouts: int = 1
    all_states: bool = False
    drop_noise_state: bool = False

    def __post_init__(self) -> None:
        for name in ("all_states", "drop_noise_state"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"distill.{name}: expected true/false, got {getattr(self, name)!r}")
        if isinstance(self.rollouts, bool) or not isinstance(self.rollouts, int) or not 1 <= self.rollouts <= 64:
            raise ValueError(f"distill.rollouts: expected an integer from 1 to 64, got {self.rollouts!r}")


def step_generator(seed: int, step: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed * 1_000_003 + step)


def _lr_at(step: int, cfg: TrainConfig) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    progress = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    return cfg.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * min(1.0, progress))))


def _optimizer_tensors(opt: torch.optim.Optimizer, params: list[torch.nn.Parameter]) -> dict[str, torch.Tensor]:
    out = {}
    for i, p in enumerate(params):
        for name, value in opt.state.get(p, {}).items():
            out[f"{i}.{name}"] = value if torch.is_tensor(value) else torch.tensor(value)
    return out


def _restore_optimizer(opt: torch.optim.Optimizer, params: list[torch.nn.Parameter], tensors: dict) -> None:
    for key, value in tensors.items():
        i, name = key.split(".", 1)
        opt.state[params[int(i)]][name] = value


def train(model: torch.nn.Module, loss_fn: LossFn, cfg: TrainConfig, out_dir: Path, desc: str = "train") -> dict:
    """Run (or resume) `cfg.steps` AdamW steps on the trainable parameters of `model`.

    Writes `out_dir/{weights,optimizer}.safetensors`, `progress.json` and appends to `losses.jsonl`. Returns
    `{"steps", "seconds", "final_loss"}`; a run that already finished returns at once.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    progress = {"step": 0, "seconds": 0.0, "final_loss": float("nan")}
    if (out_dir / MANIFEST).exists():
        progress = _resume(model, opt, params, out_dir)
    model.train()
    bar = tqdm(range(progress["step"], cfg.steps), desc=desc, initial=progress["step"], total=cfg.steps,
               dynamic_ncols=True, leave=False)
    start, running = time.time() - progress["seconds"], []
    log = (out_dir / "losses.jsonl").open("a")
    for step in bar:
        for group in opt.param_groups:
            group["lr"] = _lr_at(step, cfg)
        with autocast(params[0].device if params else "cpu", cfg.bf16):
            loss, info = loss_fn(step, step_generator(cfg.seed, step))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        running.append(loss.item())
        if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.steps:
            mean = sum(running) / len(running)
            running = []
            bar.set_postfix(loss=f"{mean:.4f}")
            log.write(json.dumps({"step": step + 1, "loss": mean, "lr": _lr_at(step, cfg), **info}) + "\n")
            log.flush()
            progress["final_loss"] = mean
        if (step + 1) % cfg.checkpoint_every == 0 or step + 1 == cfg.steps:
            progress.update(step=step + 1, seconds=time.time() - start)
            _checkpoint(model, opt, params, progress, out_dir)
    log.close()
    model.eval()
    return progress


def _checkpoint(model, opt, params, progress: dict, out_dir: Path) -> None:
    """Step-named files first, the manifest last, then the files it no longer names."""
    step = progress["step"]
    files = {}
    for role, tensors in (("weights", model.state_dict()), ("optimizer", _optimizer_tensors(opt, params))):
        name = f"{role}-{step:07d}.safetensors"
        save_tensors(out_dir / name, tensors, metadata={"step": str(step)})
        files[role] = {"name": name, "step": step, "sha256": file_sha256(out_dir / name)}
    write_json(out_dir / MANIFEST, {**progress, "files": files})
    _remove_unlisted(out_dir, files)


def _remove_unlisted(out_dir: Path, files: dict) -> None:
    """Checkpoint files the manifest does not name: older ones, or newer ones of a checkpoint a kill cut short."""
    keep = {entry["name"] for entry in files.values()}
    for role in ("weights", "optimizer"):
        for path in [out_dir / f"{role}.safetensors", *out_dir.glob(f"{role}-[0-9]*.safetensors")]:
            if path.name not in keep:
                path.unlink(missing_ok=True)


def _resume(model, opt, params, out_dir: Path) -> dict[str, Any]:
    """Load the checkpoint the manifest names (checked to be one consistent unit); returns the progress."""
    manifest = read_json(out_dir / MANIFEST)
    files = manifest.pop("files", None)
    if files is None:  # written before manifests: fixed file names, nothing to check them against
        files = {role: {"name": f"{role}.safetensors"} for role in ("weights", "optimizer")}
    else:
        for entry in files.values():
            _check_file(out_dir, entry, manifest["step"])
        _remove_unlisted(out_dir, files)
    load_state(model, out_dir / files["weights"]["name"])
    _restore_optimizer(opt, params, load_tensors(out_dir / files["optimizer"]["name"]))
    _truncate_log(out_dir / "losses.jsonl", manifest["step"])
    return manifest


def _check_file(out_dir: Path, entry: dict, step: int) -> None:
    path = out_dir / entry["name"]
    if not path.is_file():
        raise CheckpointError(f"{out_dir}: checkpoint of step {step} lacks {entry['name']}; delete {out_dir} to "
                              "retrain this stage")
    held = tensor_metadata(path).get("step")
    if entry.get("step") != step or held != str(step) or file_sha256(path) != entry.get("sha256"):
        raise CheckpointError(f"{out_dir}: inconsistent checkpoint: {MANIFEST} is of step {step} but {entry['name']} "
                              f"holds step {held} (files of different checkpoints, or a changed file); delete "
                              f"{out_dir} to retrain this stage")


def _truncate_log(path: Path, step: int) -> None:
    """Drop loss rows logged after the checkpoint a resumed run restarts from (they are logged again)."""
    if not path.is_file():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line)["step"] <= step:
                kept.append(line)
        except (json.JSONDecodeError, KeyError, TypeError):
            continue  # a line cut by a kill
    atomic_write_bytes(path, "".join(f"{line}\n" for line in kept).encode())
