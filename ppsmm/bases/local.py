"""The local pretrained base: a FlowPolicy checkpoint queried through the BasePolicy interface."""
from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import torch

from ppsmm.bases.interface import BasePolicy, Context
from ppsmm.fusion import to_tensors
from ppsmm.policy_io import load_policy
from ppsmm.registry import BASES

SHIPPED_BASE = Path(__file__).resolve().parent.parent / "assets" / "base"


def default_base_path() -> Path:
    """The shipped base checkpoint (override with the PPSMM_BASE environment variable or `--base`)."""
    return Path(os.environ.get("PPSMM_BASE", SHIPPED_BASE))


@BASES.register("local")
class LocalBase(BasePolicy):
    """Loads `config.json` + `model.safetensors`; weights stay frozen (no grad, eval mode).

    `bf16=True` runs the network under bf16 autocast (DESIGN.md section 5: ~2.6x faster on CPU); outputs are
    returned as float32.
    """

    def __init__(self, path: Path | str | None = None, bf16: bool = False):
        self.path = Path(path) if path is not None else default_base_path()
        self.policy, normalizer, self.meta = load_policy(self.path)
        for p in self.policy.parameters():
            p.requires_grad_(False)
        self.action_spec, self.schedule = self.policy.action_spec, self.policy.schedule
        self.sensor_specs = dict(self.policy.specs)
        self.action_mean, self.action_std = normalizer.mean.numpy(), normalizer.std.numpy()
        self.bf16 = bf16

    def _autocast(self):
        return torch.autocast("cpu", dtype=torch.bfloat16) if self.bf16 else contextlib.nullcontext()

    @torch.no_grad()
    def encode(self, obs: Mapping[str, Any], instruction: Sequence[str]) -> Context:
        with self._autocast():
            return self.policy.condition(to_tensors(obs, keys=list(self.sensor_specs)), list(instruction))

    @torch.no_grad()
    def velocity_from(self, x: torch.Tensor, k: torch.Tensor, context: Context) -> torch.Tensor:
        with self._autocast():
            return self.policy.velocity(x, k, context).float()
