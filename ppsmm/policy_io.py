"""Saving and loading a FlowPolicy: `config.json` (specs, action spec, schedule, policy config, normaliser) and
`model.safetensors`. No pickle anywhere."""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

import torch

from ppsmm.checkpoint import CheckpointError, load_state, read_json, save_tensors, write_json
from ppsmm.plugins import load_builtin_encoders
from ppsmm.models.flow_policy import ActionNormalizer, FlowPolicy, PolicyConfig
from ppsmm.specs import ActionSpec, FlowSchedule, SensorSpec, spec_from_dict

FORMAT = "ppsmm.flow_policy.v1"


def policy_config_json(policy: FlowPolicy, normalizer: ActionNormalizer, meta: Mapping[str, Any]) -> dict:
    return {
        "format": FORMAT,
        "specs": {k: s.to_dict() for k, s in policy.specs.items()},
        "action_spec": vars(policy.action_spec),
        "schedule": vars(policy.schedule),
        "policy": policy.config.to_dict(),
        "action_mean": normalizer.mean.tolist(),
        "action_std": normalizer.std.tolist(),
        "meta": dict(meta),
    }


def save_policy(directory: Path, policy: FlowPolicy, normalizer: ActionNormalizer, meta: Mapping[str, Any] = {},
                dtype: torch.dtype | None = None) -> None:
    """Weights (optionally cast, e.g. bf16 for the shipped base) then the config, each written atomically."""
    save_policy_weights(directory, policy, dtype)
    write_json(Path(directory) / "config.json", policy_config_json(policy, normalizer, meta))


def save_policy_weights(directory: Path, policy: FlowPolicy, dtype: torch.dtype | None = None) -> None:
    """`model.safetensors` alone (atomic); the caller writes `config.json` after it, which marks the save done.
    A low-rank task delta is saved merged (`FlowPolicy.saved_state`): the file loads as a plain FlowPolicy."""
    save_tensors(Path(directory) / "model.safetensors", policy.saved_state(), dtype=dtype)


def build_policy(cfg: Mapping[str, Any]) -> tuple[FlowPolicy, ActionNormalizer]:
    load_builtin_encoders()  # checkpoints name their encoders; library users need not import `encoders` first
    if cfg.get("format") != FORMAT:
        raise CheckpointError(f"config.json: format must be {FORMAT!r}, got {cfg.get('format')!r}")
    specs = {k: SensorSpec.from_dict(v) for k, v in cfg["specs"].items()}
    policy = FlowPolicy(specs, spec_from_dict(ActionSpec, cfg["action_spec"]), PolicyConfig.from_dict(cfg["policy"]),
                        spec_from_dict(FlowSchedule, cfg["schedule"]))
    return policy, ActionNormalizer(torch.tensor(cfg["action_mean"]), torch.tensor(cfg["action_std"]))


def load_policy(directory: Path) -> tuple[FlowPolicy, ActionNormalizer, dict[str, Any]]:
    """The policy in eval mode, its action normaliser and the `meta` dict it was saved with."""
    directory = Path(directory)
    cfg = read_json(directory / "config.json")
    policy, normalizer = build_policy(cfg)
    load_state(policy, directory / "model.safetensors")
    return policy.eval(), normalizer, cfg.get("meta", {})
