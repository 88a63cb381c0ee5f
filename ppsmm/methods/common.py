"""What every method shares: the run context, resumable stages, and the run directory's record of its method."""
from __future__ import annotations

import abc
import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ppsmm.bases.interface import BasePolicy
from ppsmm.checkpoint import CheckpointError, read_json, read_timings, write_json
from ppsmm.data import DemoData
from ppsmm.models.flow_policy import ActionNormalizer, FlowPolicy, PolicyConfig
from ppsmm.policies import ChunkPolicy
from ppsmm.policy_io import load_policy, save_policy
from ppsmm.pps.proxy import DEFAULT_PROXY
from ppsmm.registry import METHODS
from ppsmm.specs import SpecError
from ppsmm.training import LossFn, TrainConfig, train


@dataclass
class RunContext:
    """Everything a method's training needs. Every method gets the same data, steps and batch size."""

    task: str
    data: DemoData
    base: BasePolicy
    run_dir: Path
    train: TrainConfig = TrainConfig()
    proxy: PolicyConfig = DEFAULT_PROXY
    extra_keys: tuple[str, ...] = ()
    stage_seconds: dict[str, float] = field(default_factory=dict)

    @property
    def normalizer(self) -> ActionNormalizer:
        import torch
        return ActionNormalizer(torch.as_tensor(self.base.action_mean), torch.as_tensor(self.base.action_std))

    def proxy_specs(self) -> dict:
        """The task's sensors the proxy reads: everything the dataset has (RGB, state and the extra sensor)."""
        return dict(self.data.sensor_specs)


class Method(abc.ABC):
    """A registered method: `train(ctx)` writes stages into `ctx.run_dir`; `load(...)` gives a ChunkPolicy."""

    name: str = ""
    needs_training: bool = True

    @abc.abstractmethod
    def train(self, ctx: RunContext) -> None: ...

    @abc.abstractmethod
    def load(self, run_dir: Path, base: BasePolicy, instruction: str, gamma: float) -> ChunkPolicy: ...

    @classmethod
    def describe(cls) -> str:
        return (cls.__doc__ or "").strip().splitlines()[0]


def run_stage(ctx: RunContext, name: str, build: Callable[[], FlowPolicy], loss: Callable[[FlowPolicy], LossFn],
              train_cfg: TrainConfig | None = None) -> FlowPolicy:
    """Train one stage into `run_dir/name/` (resumable) and save it as `run_dir/name/model/`; a finished stage
    is loaded instead of retrained."""
    model_dir = ctx.run_dir / name / "model"
    if (model_dir / "config.json").exists():
        return load_policy(model_dir)[0]
    policy = build()
    cfg = train_cfg or ctx.train
    start = time.time()
    progress = train(policy, loss(policy), cfg, ctx.run_dir / name, desc=f"{ctx.task}/{name}")
    save_policy(model_dir, policy, ctx.normalizer, {"stage": name, "task": ctx.task, "train_seconds":
                                                     progress["seconds"], "steps": cfg.steps})
    ctx.stage_seconds[name] = time.time() - start
    return policy


def stage_seconds(run_dir: Path) -> float:
    """Total training wall time of a run: its stages' training loops plus the data work it did for them
    (`timings.json`: base trajectories, base chunks, base rollouts)."""
    total = sum(read_timings(run_dir).values())
    for cfg in Path(run_dir).glob("*/model/config.json"):
        total += float(read_json(cfg)["meta"].get("train_seconds", 0.0))
    return total


def train_run(method_name: str, ctx: RunContext, record: dict[str, Any]) -> None:
    """Write `run.json` (the run knows its method and task), then train the method's stages."""
    method = METHODS.get(method_name)()
    ctx.run_dir.mkdir(parents=True, exist_ok=True)
    run_json = ctx.run_dir / "run.json"
    if run_json.exists():
        old = read_json(run_json)
        if (old["method"], old["task"]) != (method_name, ctx.task):
            raise SpecError(f"run dir {ctx.run_dir}: holds method={old['method']!r} task={old['task']!r}, "
                            f"got method={method_name!r} task={ctx.task!r}; use another --out")
    write_json(run_json, {"method": method_name, "task": ctx.task, "train": dataclasses.asdict(ctx.train),
                          "proxy": ctx.proxy.to_dict(), "status": "training", **record})
    method.train(ctx)
    info = read_json(run_json)
    info.update(status="done", train_seconds=stage_seconds(ctx.run_dir))
    write_json(run_json, info)


def load_run(run_dir: Path, base: BasePolicy, gamma: float, task: str | None = None) -> tuple[ChunkPolicy, dict]:
    """The trained method of `run_dir` as a ChunkPolicy; `task` (if given) must match the run's task."""
    info = read_json(Path(run_dir) / "run.json")
    if info.get("status") != "done":
        raise CheckpointError(f"run {run_dir}: training has not finished (status {info.get('status')!r})")
    if task is not None and info["task"] != task:
        raise SpecError(f"run {run_dir}: trained for task {info['task']!r}, got --task {task!r}")
    method = METHODS.get(info["method"])()
    return method.load(Path(run_dir), base, info["instruction"], gamma), info


def proxy_mean_std(base: BasePolicy) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(base.action_mean), np.asarray(base.action_std)
