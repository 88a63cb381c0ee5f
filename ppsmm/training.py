"""A short, resumable training loop around a pure `loss_fn(step, generator) -> (loss, info)`.

Resuming after `kill -9`: weights and AdamW moments are checkpointed as safetensors with a JSON progress file;
each step's randomness comes from a generator seeded by (seed, step), so a resumed run draws the same batches an
uninterrupted one would.
"""
from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import torch
from tqdm import tqdm

from ppsmm.checkpoint import load_state, load_tensors, read_json, save_tensors, write_json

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
    if (out_dir / "progress.json").exists():
        progress = read_json(out_dir / "progress.json")
        load_state(model, out_dir / "weights.safetensors")
        _restore_optimizer(opt, params, load_tensors(out_dir / "optimizer.safetensors"))
    model.train()
    bar = tqdm(range(progress["step"], cfg.steps), desc=desc, initial=progress["step"], total=cfg.steps,
               dynamic_ncols=True, leave=False)
    start, running = time.time() - progress["seconds"], []
    log = (out_dir / "losses.jsonl").open("a")
    for step in bar:
        for group in opt.param_groups:
            group["lr"] = _lr_at(step, cfg)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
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
    # Weights and optimizer first, progress last: progress.json only ever points at complete files.
    save_tensors(out_dir / "weights.safetensors", model.state_dict())
    save_tensors(out_dir / "optimizer.safetensors", _optimizer_tensors(opt, params))
    write_json(out_dir / "progress.json", progress)
