"""Weights as safetensors, configs as JSON; atomic writes, no pickle on load."""
from __future__ import annotations

import json
import os
import secrets
from pathlib import Path
from typing import Any, Mapping

import torch


class CheckpointError(ValueError):
    """A missing, truncated or corrupted checkpoint; the message names the file."""


def _create_temporary(path: Path) -> tuple[int, Path]:
    """A new hidden file beside `path`, opened for writing. Unlike `mkstemp` (always 0600) it is created with mode
    0666 so the kernel applies the umask: the result has the permissions any other file the user writes gets."""
    while True:
        tmp = path.parent / f".{path.name}.{secrets.token_hex(6)}.tmp"
        try:
            return os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), tmp
        except FileExistsError:
            continue


def cache_root() -> Path:
    """The user-level cache every derived file without a folder of its own goes under: `$PPSMM_CACHE_DIR`, else
    `~/.cache/ppsmm` (a read-only dataset's feature caches, processed mesh objects)."""
    return Path(os.environ.get("PPSMM_CACHE_DIR") or Path.home() / ".cache" / "ppsmm")


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write to a temporary file beside `path`, fsync, then rename: a crash never leaves a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = _create_temporary(path)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(Path(path), (json.dumps(obj, indent=2, sort_keys=True) + "\n").encode())


def read_json(path: Path) -> Any:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: file not found")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise CheckpointError(f"{path}: not valid JSON ({err})") from err


def save_tensors(path: Path, tensors: Mapping[str, torch.Tensor], dtype: torch.dtype | None = None,
                 metadata: Mapping[str, str] | None = None) -> None:
    """Save a flat tensor dict as safetensors (optionally casting floating tensors to `dtype`, e.g. bf16), with
    optional string `metadata` in the file's header (e.g. the training step it holds)."""
    from safetensors.torch import save

    out = {}
    for name, t in tensors.items():
        t = t.detach().cpu()
        out[name] = (t.to(dtype) if dtype is not None and t.is_floating_point() else t).contiguous()
    atomic_write_bytes(Path(path), save(out, metadata=dict(metadata) if metadata else None))


def tensor_metadata(path: Path) -> dict[str, str]:
    """The string metadata in a safetensors header (`{}` if none), read without loading the tensors."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            size = int.from_bytes(f.read(8), "little")
            header = json.loads(f.read(size)) if 0 < size <= 100_000_000 else None
    except (OSError, ValueError) as err:
        raise CheckpointError(f"{path}: not a valid safetensors file (truncated or corrupted?): {err}") from err
    if not isinstance(header, dict):
        raise CheckpointError(f"{path}: not a valid safetensors file (truncated or corrupted?)")
    return dict(header.get("__metadata__") or {})


def load_tensors(path: Path) -> dict[str, torch.Tensor]:
    """Load safetensors; a truncated or corrupted file raises CheckpointError naming it."""
    from safetensors import SafetensorError
    from safetensors.torch import load

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: file not found")
    try:
        return load(path.read_bytes())
    except (SafetensorError, ValueError, RuntimeError) as err:
        raise CheckpointError(f"{path}: not a valid safetensors file (truncated or corrupted?): {err}") from err


def load_state(module: torch.nn.Module, path: Path) -> None:
    """Load weights into `module`, casting to its dtypes; missing or unexpected names raise CheckpointError.
    A module whose saved names changed between versions maps older files with its `upgrade_state(tensors)`."""
    tensors = load_tensors(path)
    upgrade = getattr(module, "upgrade_state", None)
    if callable(upgrade):
        tensors = upgrade(tensors)
    own = module.state_dict()
    missing, unexpected = sorted(set(own) - set(tensors)), sorted(set(tensors) - set(own))
    if missing or unexpected:
        raise CheckpointError(f"{path}: weights do not match the model: missing {missing[:5]}, "
                              f"unexpected {unexpected[:5]}")
    for name, t in tensors.items():
        if own[name].shape != t.shape:
            raise CheckpointError(f"{path}: {name}: expected shape {tuple(own[name].shape)}, got {tuple(t.shape)}")
    module.load_state_dict({n: t.to(own[n].dtype) for n, t in tensors.items()})


def saved_state(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """What a saved model or a snapshot holds of `module`: its `saved_state()` where it defines one (a FlowPolicy
    with a low-rank task delta saves it merged into plain weights), else its `state_dict()`. Checkpoints for
    resuming always hold the `state_dict()`."""
    own = getattr(module, "saved_state", None)
    return own() if callable(own) else module.state_dict()


TIMINGS = "timings.json"


def record_timing(run_dir: Path, name: str, seconds: float) -> None:
    """Add `name: seconds` to `run_dir/timings.json`: work a run does besides its training loops (base rollouts,
    cached base chunks), counted in its training time so every method pays for its own data."""
    path = Path(run_dir) / TIMINGS
    timings = read_json(path) if path.exists() else {}
    timings[name] = float(seconds)
    write_json(path, timings)


def read_timings(run_dir: Path) -> dict[str, float]:
    path = Path(run_dir) / TIMINGS
    return read_json(path) if path.exists() else {}
