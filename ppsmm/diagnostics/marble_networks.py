"""Which network the Marble probe reads (`ppsmm.diagnostics.marble_probe`), found from what `--run` names.

`--run` may name
- a run folder (`run.json`, from `ppsmm train`): `--proxy task` is its last stage's network (a PPS run's task
  proxy, `task/model`; a Specialist's only network), `--proxy reference` the reference proxy of a PPS-family run
  (its `reference_stage`, `reference/model` or `reference_no_vel/model`);
- a stage folder holding `model/` (a run's stage, or a `ppsmm study stage2` variant such as `marble-1k/lr3-aug`);
- a model folder itself (`config.json` + `model.safetensors`, any FlowPolicy checkpoint).

The network must read Marble's sensors, a `pointcloud/*` key among them: the probe renders Marble's layouts for it.
`--fresh` builds the same config with seed-fixed random weights instead of loading the trained ones (the frozen,
pretrained RGB backbones a config names still load: they are never trained), the control for what training added.
"""
from __future__ import annotations

from pathlib import Path

import torch

from ppsmm.checkpoint import CheckpointError, read_json
from ppsmm.methods.run_record import RUN_JSON, STAGE_CONFIG
from ppsmm.models.flow_policy import FlowPolicy
from ppsmm.policy_io import build_policy, load_policy
from ppsmm.registry import METHODS, TASKS

TASK = "marble"
WEIGHTS = "model.safetensors"
PROXIES = ("task", "reference")


def _is_model(folder: Path) -> bool:
    return (folder / STAGE_CONFIG).is_file() and (folder / WEIGHTS).is_file()


def _run_model(run: Path, proxy: str) -> tuple[Path, str]:
    """A run folder's network for `proxy`: `(model folder, name)`."""
    info = read_json(run / RUN_JSON)
    if info.get("task") != TASK:
        raise ValueError(f"--run: expected a {TASK!r} run, got task {info.get('task')!r} ({run / RUN_JSON})")
    method_name = info.get("method")
    method = METHODS.get(method_name)()
    if proxy == "reference":
        stage = getattr(method, "reference_stage", None)
        if stage is None:
            raise ValueError(f"--proxy reference: expected a PPS-family run (one with a reference proxy), got a "
                             f"{method_name!r} run ({run})")
        name = "reference"
    else:
        stage, name = method.stages[-1], ("task_proxy" if hasattr(method, "reference_stage") else method_name)
    if not _is_model(run / stage / "model"):
        raise ValueError(f"--run: expected a finished stage {stage!r} ({run / stage / 'model'} with {STAGE_CONFIG} "
                         f"and {WEIGHTS}), got none")
    return run / stage / "model", name


def model_dir(path: Path, proxy: str = "task") -> tuple[Path, str]:
    """`--run PATH` -> `(the model folder, the network's name)`: the run's proxy, the stage folder's model (named
    after the folder) or the model folder itself (`model`)."""
    path = Path(path)
    if proxy not in PROXIES:
        raise ValueError(f"--proxy: expected one of {list(PROXIES)}, got {proxy!r}")
    if (path / RUN_JSON).is_file():
        return _run_model(path, proxy)
    if proxy != "task":
        raise ValueError(f"--proxy {proxy}: expected a run folder (with {RUN_JSON}) to choose a proxy in, got {path}")
    if _is_model(path):
        return path, "model"
    if _is_model(path / "model"):
        return path / "model", path.name
    held = sorted(p.name for p in path.iterdir())[:8] if path.is_dir() else "nothing: no such folder"
    raise ValueError(f"--run: expected a run folder ({RUN_JSON}), a stage folder (model/) or a model folder "
                     f"({STAGE_CONFIG} + {WEIGHTS}), got {path} (holding {held})")


def check_marble(policy: FlowPolicy, where: Path) -> None:
    """The policy reads Marble's sensors as Marble declares them, a `pointcloud/*` key among them."""
    cls = TASKS.get(TASK)
    marble = cls.specs_for(cls.Config())
    keys = list(policy.obs_encoder.keys)
    wrong = [k for k in keys if marble.get(k) != policy.obs_encoder.specs[k]]
    if wrong or not any(k.startswith("pointcloud/") for k in keys):
        raise ValueError(f"--run: expected a Marble policy (sensors among {sorted(marble)} as Marble declares them, "
                         f"a pointcloud/* key among them), got sensors {keys} ({where})")


def load_network(model: Path, fresh: bool = False, seed: int = 0) -> FlowPolicy:
    """The model folder's policy in eval mode: its trained weights, or (`fresh`) its config's random
    initialisation under `torch.manual_seed(seed)`; checked to be a Marble policy."""
    try:
        if fresh:
            torch.manual_seed(seed)
            policy = build_policy(read_json(model / STAGE_CONFIG))[0].eval()
        else:
            policy = load_policy(model)[0]
    except CheckpointError as exc:
        raise ValueError(f"--run: expected a FlowPolicy model folder, got {model} ({exc})") from None
    check_marble(policy, model)
    return policy
