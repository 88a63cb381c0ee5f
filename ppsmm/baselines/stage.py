"""A resumable training stage for baseline modules that are not a plain FlowPolicy."""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable

from torch import nn

from ppsmm.checkpoint import write_json
from ppsmm.methods.common import RunContext
from ppsmm.training import LossFn, TrainConfig, train

STAGE_CONFIG = "config.json"


def stage_done(model_dir: Path) -> bool:
    """A stage is finished once its `config.json` exists (it is always written last)."""
    return (Path(model_dir) / STAGE_CONFIG).exists()


def train_stage(ctx: RunContext, name: str, module: nn.Module, loss: LossFn, save: Callable[[Path], dict[str, Any]],
                train_cfg: TrainConfig | None = None) -> nn.Module:
    """Train `module` with `ppsmm.training.train` into `run_dir/name/` (resumable after a kill), then
    `save(model_dir)` (writes the weights, returns the config) and write `model_dir/config.json` last.

    The config gets `meta.train_seconds`, which `ppsmm.methods.common.stage_seconds` sums into `run.json`.
    """
    model_dir = ctx.run_dir / name / "model"
    cfg = train_cfg or ctx.train
    start = time.time()
    progress = train(module, loss, cfg, ctx.run_dir / name, desc=f"{ctx.task}/{name}")
    config = save(model_dir)
    config["meta"] = {**config.get("meta", {}), "stage": name, "task": ctx.task, "steps": cfg.steps,
                      "train_seconds": progress["seconds"]}
    write_json(model_dir / STAGE_CONFIG, config)
    ctx.stage_seconds[name] = time.time() - start
    return module
