"""The method contract (`Method`, trained from a `RunContext` of `ppsmm.methods.context`), and the run directory's
record of its method. The bench and the CLI reach methods only through `METHODS` and this contract."""
from __future__ import annotations

import abc
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping

import numpy as np
import torch

from ppsmm import overrides as overrides_module
from ppsmm.methods import run_record
from ppsmm.bases.interface import BasePolicy
from ppsmm.checkpoint import read_json, read_timings
from ppsmm.methods.context import RunContext
from ppsmm.policies import ChunkPolicy
from ppsmm.registry import METHODS
from ppsmm.specs import SpecError
from ppsmm.steering import DEFAULT_STEERING_STRENGTH, check_strength, parse_schedule
from ppsmm.training import seed_everything

VelocityFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class NoConfig:
    """The config of a method without options of its own."""


@dataclass(frozen=True)
class LoadOptions:
    """How a trained run is loaded as a policy (`Method.load`), checked once by `load_method_policy`.

    Attributes:
        steering_strength: gamma, for a method that `uses_steering_strength`.
        steering_schedule: gamma over denoising time (`ppsmm.steering.STEERING_SCHEDULES`, e.g. `interval:0.5,1`),
            for a method that `uses_steering_strength`; `constant` is the paper's rule.
        checkpoint: a training step whose snapshot to load instead of the final weights (`loads_snapshots`).
        device: where the method's own networks run (None: where the base runs).
    """

    steering_strength: float = DEFAULT_STEERING_STRENGTH
    steering_schedule: str = "constant"
    checkpoint: int | None = None
    device: torch.device | str | None = None

    def __post_init__(self) -> None:
        check_strength(self.steering_strength)
        parse_schedule(self.steering_schedule)  # an unknown schedule names the registered ones
        if self.checkpoint is not None and (isinstance(self.checkpoint, bool) or not isinstance(self.checkpoint, int)
                                            or self.checkpoint < 1):
            raise SpecError(f"checkpoint: expected a training step >= 1, got {self.checkpoint!r}")

    def check_for(self, method: "Method") -> "LoadOptions":
        """This, if `method` can load it: a snapshot only from one that `loads_snapshots`, a schedule only for one
        that `uses_steering_strength`; a SpecError naming the option otherwise."""
        name = type(method).__name__
        if self.checkpoint is not None and not method.loads_snapshots:
            raise SpecError(f"checkpoint: {name} loads only its final weights (loads_snapshots is False), got "
                            f"checkpoint={self.checkpoint!r}")
        if self.steering_schedule != "constant" and not method.uses_steering_strength:
            raise SpecError(f"steering_schedule: {name} does not steer (uses_steering_strength is False), got "
                            f"{self.steering_schedule!r}")
        return self


class Method(abc.ABC):
    """A registered method: `train(ctx)` writes its stages into `ctx.run_dir`; `load(run_dir, base, instruction)`
    gives its ChunkPolicy. Class attributes declare what the bench and the CLI need to know about it:

    A method owns its config: `Config`, a frozen dataclass (`NoConfig` for none), given to the constructor and
    created by `create_method(name, overrides)`; the commands reach its fields as `--set <method>.<field>=...`, and
    it is recorded in `run.json` and part of the run's key (`run_record.train_key`).

    Attributes:
        Config: the method's config dataclass; `self.config` is an instance of it.
        needs_training: False for a method that only loads (the base alone).
        shares_run_with: the registered method whose run this one loads (same training, other inference), or None.
        uses_steering_strength: `load` takes `steering_strength` (gamma, `--gamma`).
        diagnostics: names of extra policies built from the same run (`load_diagnostic`), e.g. PPS's task proxy
            sampled alone.
        velocity_fields: names of the velocity fields `load_velocity_fields` gives for the alignment analysis.
        loads_snapshots: `load` and `load_diagnostic` take `checkpoint: int | None`, the training step whose
            snapshot (`TrainConfig.snapshot_steps`) to load instead of the final weights (the bench's budget
            axis); `snapshot_steps(run_dir)` lists the steps a run holds. For a method of several stages the step
            is one of its last stage; the earlier stages are their final weights.
        reports_flops: the bench's cost study counts the FLOPs of one training step of each of its stages (the
            paper compares PPS's training cost with LoRA-MM's).
        stages: the run's training stages in order (each a folder of the run, `<stage>/model` once finished);
            `ppsmm bench --status` lists those not begun yet beside the running one.
        adopts_stages: stage name -> the registered method whose run trains that stage with the same code and
            inputs (`pps-no-tune` adopts PPS's reference: only its stage 2 differs). `train_run` given that
            method's run as a donor copies its finished stage instead of training it again, when the two runs'
            keys agree apart from the method and the snapshot steps (`run_record.adoptable`).
    """

    Config: type = NoConfig
    needs_training: bool = True
    reports_flops: bool = False
    shares_run_with: str | None = None
    uses_steering_strength: bool = False
    diagnostics: tuple[str, ...] = ()
    velocity_fields: tuple[str, ...] = ()
    loads_snapshots: bool = False
    stages: tuple[str, ...] = ()
    adopts_stages: Mapping[str, str] = {}

    def __init__(self, config: Any | None = None):
        config = type(self).Config() if config is None else config
        if not isinstance(config, type(self).Config):
            raise SpecError(f"{type(self).__name__}: expected a config of type {type(self).Config.__name__}, got "
                            f"{type(config).__name__}")
        self.config = config

    @abc.abstractmethod
    def train(self, ctx: RunContext) -> None: ...

    @abc.abstractmethod
    def load(self, run_dir: Path, base: BasePolicy, instruction: str,
             options: "LoadOptions" = None) -> ChunkPolicy:  # type: ignore[assignment]
        """The trained policy, loaded as `options` say (`LoadOptions`, checked by `load_method_policy` against
        what the method declares it can do: `uses_steering_strength`, `loads_snapshots`). A method's networks run
        on `options.device` (None: where the base runs); actions come back as CPU numpy either way."""

    def trainable_parameters(self, run_dir: Path) -> dict[str, int]:
        """Trainable parameters of each trained stage of a run (`stage -> count`); the base alone has none."""
        return {}

    def snapshot_steps(self, run_dir: Path) -> list[int]:
        """The training steps whose snapshots `load(..., checkpoint=step)` can load from this run (sorted)."""
        return []

    def load_diagnostic(self, name: str, run_dir: Path, base: BasePolicy, instruction: str,
                        options: "LoadOptions" = None) -> ChunkPolicy:  # type: ignore[assignment]
        """The diagnostic policy `name`, loaded as `options` say (a snapshot, a device)."""
        raise SpecError(f"diagnostic: expected one of {list(self.diagnostics)} for {type(self).__name__}, "
                        f"got {name!r}")

    def load_velocity_fields(self, run_dir: Path, base: BasePolicy, instruction: str,
                             obs: Mapping[str, np.ndarray]) -> dict[str, VelocityFn]:
        """Velocity functions `(x (B, H, A), k (B,)) -> (B, H, A)` at fixed observations `obs`, by name."""
        return {}

    @classmethod
    def describe(cls) -> str:
        return (cls.__doc__ or "").strip().splitlines()[0]


def create_method(name: str, overrides: Mapping[str, Any] | None = None) -> Method:
    """The registered method `name` with its `Config` and `overrides` on it (`{"distill.rollouts": 4}`, dotted
    paths inside the config, as `--set <name>.<path>=value` gives them; unknown keys name the close matches)."""
    cls = METHODS.get(name)
    config = cls.Config()
    for path, value in (overrides or {}).items():
        config = overrides_module.apply(config, path, value, name)
    return cls(config)


def config_from_record(name: str, recorded: Mapping[str, Any] | None) -> Method:
    """The method of a run as `run.json` recorded its config (`method_config`; the default for a run from before
    configs were recorded)."""
    # An empty section is a config whose fields are all at their (unkeyed) defaults: nothing to set.
    return create_method(name, {k: v for k, v in overrides_module.leaves(recorded or {}) if v != {}})


def load_method_policy(method: Method, run_dir: Path, base: BasePolicy, instruction: str,
                       steering_strength: float = DEFAULT_STEERING_STRENGTH, checkpoint: int | None = None,
                       device: torch.device | None = None, steering_schedule: str = "constant") -> ChunkPolicy:
    """`method.load(...)` with these options, checked against what the method can load (`LoadOptions`)."""
    options = LoadOptions(steering_strength, steering_schedule, checkpoint, device).check_for(method)
    return method.load(Path(run_dir), base, instruction, options)


def stage_budgets(run_dir: Path) -> dict[str, dict[str, Any]]:
    """What each finished stage of a run was trained with, from its saved config: `{stage: {"steps", "lr",
    "flops_per_step", "machines", "paused_seconds"}}` (None for what a stage saved before stages recorded it;
    `machines`: where its steps ran, `ppsmm.training.train`; `paused_seconds`: stops its training time leaves out,
    `ppsmm.train_clock`)."""
    out = {}
    for cfg in sorted(Path(run_dir).glob("*/model/config.json")):
        meta = read_json(cfg).get("meta", {})
        out[meta.get("stage", cfg.parent.parent.name)] = {"steps": meta.get("steps"), "lr": meta.get("lr"),
                                                           "flops_per_step": meta.get("flops_per_step"),
                                                           "machines": meta.get("machines"),
                                                           "paused_seconds": meta.get("paused_seconds")}
    return out


def stage_seconds(run_dir: Path) -> float:
    """Total training wall time of a run: its stages' training loops plus the data work it did for them
    (`timings.json`: base trajectories, base chunks, base rollouts)."""
    total = sum(read_timings(run_dir).values())
    for cfg in Path(run_dir).glob("*/model/config.json"):
        total += float(read_json(cfg)["meta"].get("train_seconds", 0.0))
    return total


def train_run(method_name: str, ctx: RunContext, record: dict[str, Any], restart: bool = False,
              donors: Mapping[str, Path] | None = None, method: Method | None = None) -> None:
    """Train the method's stages into `ctx.run_dir`, resuming a run of the same key; `run.json` records the key.

    A run dir of another key is refused (naming what differs) before anything is written, unless `restart`
    discards it. `ctx.train.seed` seeds everything the run creates, so the same key gives the same weights.
    `donors` (method -> run dir): finished runs whose stages named in `Method.adopts_stages` are copied instead
    of trained, where `run_record.adoptable` finds the keys in agreement; `run.json` records what was adopted.
    `method`: the method instance with its config (`create_method`); None: the method's default config.
    """
    method = METHODS.get(method_name)() if method is None else method  # `create_method` with its config
    key = run_record.train_key(method_name, ctx, method.config)
    if restart:
        run_record.discard_run(ctx.run_dir)
    run_record.check_run_dir(ctx.run_dir, key)
    new_run = not (ctx.run_dir / run_record.RUN_JSON).is_file()
    if run_record.is_done(ctx.run_dir):  # the same key, finished: verified, and its record left as it is
        run_record.verify_done(ctx.run_dir, key)
        return
    adopted = {stage: Path(donors[owner]) for stage, owner in method.adopts_stages.items()
               if owner in (donors or {}) and run_record.adoptable(Path(donors[owner]), stage, key)}
    if adopted:
        record = {**record, "adopted_stages": {s: str(d) for s, d in adopted.items()}}
    run_record.start_run(ctx, key, record)
    for stage, donor in adopted.items():
        run_record.adopt_stage(donor, stage, ctx.run_dir)
    seed_everything(ctx.train.seed)
    try:
        method.train(ctx)
    except Exception:
        run_record.remove_if_untrained(ctx.run_dir, new_run)
        raise
    run_record.finish_run(ctx.run_dir, stage_seconds(ctx.run_dir))


def load_run(run_dir: Path, base: BasePolicy, gamma: float, task: str | None = None,
             allow_other_base: bool = False, device: torch.device | None = None, checkpoint: int | None = None,
             diagnostic: str | None = None, steering_schedule: str = "constant") -> tuple[ChunkPolicy, dict]:
    """The trained method of `run_dir` as a ChunkPolicy, and its record (with `fingerprint`). `task` (if given)
    must match the run's task; a base other than the run's is refused unless `allow_other_base`. The method's
    networks run on `device` (None: where the base runs). `checkpoint`: a training step's snapshot instead of the
    final weights; `diagnostic`: one of the method's `diagnostics` (e.g. PPS's "task-proxy") instead of the method;
    `steering_schedule`: gamma over denoising time for a steering method (`ppsmm.steering`)."""
    info = read_json(Path(run_dir) / "run.json")
    run_record.check_loadable(Path(run_dir), info, base, task, allow_other_base)
    method = config_from_record(info["method"], info.get("method_config"))
    if diagnostic is None:
        policy = load_method_policy(method, Path(run_dir), base, info["instruction"], gamma, checkpoint, device,
                                    steering_schedule)
    else:
        options = LoadOptions(gamma, checkpoint=checkpoint, device=device).check_for(method)
        policy = method.load_diagnostic(diagnostic, Path(run_dir), base, info["instruction"], options)
    return policy, info


def run_label(method: str, checkpoint: int | None = None, diagnostic: str | None = None) -> str:
    """The name an evaluation records for what it ran: `pps`, `pps/task-proxy`, `specialist@1000`, ..."""
    return method + (f"/{diagnostic}" if diagnostic else "") + (f"@{checkpoint}" if checkpoint is not None else "")
