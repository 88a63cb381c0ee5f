"""The local pretrained base: a FlowPolicy checkpoint queried through the BasePolicy interface."""
from __future__ import annotations

import functools
import json
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

import torch

from ppsmm.provenance import file_sha256
from ppsmm.bases.interface import BasePolicy, Context
from ppsmm.fusion import to_tensors
from ppsmm.policy_io import load_policy
from ppsmm.precision import autocast, module_device
from ppsmm.registry import BASES

SHIPPED_BASE = Path(__file__).resolve().parent.parent / "assets" / "base"
CHECKPOINT_FILES = ("config.json", "model.safetensors")


def default_base_path() -> Path:
    """The shipped base checkpoint (override with the PPSMM_BASE environment variable or `--base`)."""
    return Path(os.environ.get("PPSMM_BASE", SHIPPED_BASE))


def check_checkpoint_folder(path: Path) -> None:
    """A one-line FileNotFoundError naming what is missing, before any loading."""
    if not path.is_dir():
        raise FileNotFoundError(f"base {str(path)!r}: expected a checkpoint folder or ws://HOST:PORT, got no such "
                                "folder (make one with `ppsmm pretrain-base`)")
    config = path / "config.json"
    if config.is_file() and _is_lerobot_config(config):
        raise FileNotFoundError(f"base {str(path)!r}: a lerobot policy checkpoint, not a ppsmm one; pass it as "
                                f"--base lerobot:{path}")
    missing = [name for name in CHECKPOINT_FILES if not (path / name).is_file()]
    if missing:
        raise FileNotFoundError(f"base {str(path)!r}: expected a checkpoint folder with {' and '.join(CHECKPOINT_FILES)}, "
                                f"{', '.join(missing)} missing")


def _is_lerobot_config(path: Path) -> bool:
    """Whether a `config.json` is a lerobot policy's (it names a policy `type` and no ppsmm `format`)."""
    try:
        cfg = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(cfg, dict) and "format" not in cfg and "type" in cfg


@functools.lru_cache(maxsize=16)
def _sha256(path: Path, size: int, mtime_ns: int) -> str:
    """Keyed on size and mtime too, so a checkpoint rewritten in place is hashed again."""
    return file_sha256(path)


def weights_sha256(path: Path) -> str:
    """Hex sha256 of a weights file, computed once per file version."""
    stat = Path(path).stat()
    return _sha256(Path(path).resolve(), stat.st_size, stat.st_mtime_ns)


@BASES.register("local")
class LocalBase(BasePolicy):
    """Loads `config.json` + `model.safetensors`; weights stay frozen (no grad, eval mode).

    `bf16=True` runs the network under bf16 autocast (`--precision bf16`, or `auto` where the hardware computes
    bf16 natively: ~2.6x faster than fp32 on a CPU with AVX512-BF16, docs/design.md section 5); fp32 by default,
    the same floats on every CPU of a kind. Outputs are returned as float32.
    """

    movable = True

    def __init__(self, path: Path | str | None = None, bf16: bool = False):
        self.path = Path(path) if path is not None else default_base_path()
        self.source = str(self.path)
        check_checkpoint_folder(self.path)
        self.policy, normalizer, self.meta = load_policy(self.path)
        for p in self.policy.parameters():
            p.requires_grad_(False)
        self.action_spec, self.schedule = self.policy.action_spec, self.policy.schedule
        self.sensor_specs = dict(self.policy.specs)
        self.action_mean, self.action_std = normalizer.mean.numpy(), normalizer.std.numpy()
        self.bf16 = bf16
        # Hashed right after loading, so the fingerprint names the weights in use even if the file changes later.
        self._fingerprint = weights_sha256(self.path / "model.safetensors")

    @classmethod
    def from_spec(cls, spec: str, bf16: bool = False) -> "LocalBase":
        return cls(spec, bf16=bf16)

    def fingerprint(self) -> str:
        """Hex sha256 of `model.safetensors` as loaded."""
        return self._fingerprint

    @property
    def device(self) -> torch.device:
        return module_device(self.policy)

    def to(self, device: torch.device | str) -> "LocalBase":
        """Run the network on `device` (`--device`); callers keep passing and receiving tensors where they are:
        inputs are moved to the network, velocities come back on the device of `x`."""
        self.policy.to(device)
        return self

    def _autocast(self):
        return autocast(self.device, self.bf16)

    @torch.no_grad()
    def encode(self, obs: Mapping[str, Any], instruction: Sequence[str]) -> Context:
        with self._autocast():
            return self.policy.condition(to_tensors(obs, device=self.device, keys=list(self.sensor_specs)),
                                         list(instruction))

    @torch.no_grad()
    def velocity_from(self, x: torch.Tensor, k: torch.Tensor, context: Context) -> torch.Tensor:
        device = self.device
        with self._autocast():
            return self.policy.velocity(x.to(device), k.to(device), context).float().to(x.device)
