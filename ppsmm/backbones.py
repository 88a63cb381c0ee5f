"""Pretrained RGB backbones for the proxies (the role DINOv3 plays for the PPS authors, who fine-tune it jointly).

A shipped backbone is a folder `ppsmm/assets/backbones/NAME/` (written by `ppsmm.pretrained_backbone`) holding
`model.safetensors` (one conv backbone per camera, tensors prefixed `CAMERA.`), `config.json` (how it was made) and
`MODEL_CARD.md`. An encoder names one as `NAME/CAMERA` (`suite/front`), or gives a `.safetensors` file of a single
backbone. Weights only, never code.
"""
from __future__ import annotations

import hashlib
from functools import lru_cache
from pathlib import Path
from typing import Any, Mapping

import torch

from ppsmm.specs import SpecError

BACKBONE_DIR = Path(__file__).resolve().parent / "assets" / "backbones"
WEIGHTS = "model.safetensors"


def shipped_backbones() -> list[str]:
    """Names of the shipped backbone folders."""
    return sorted(p.name for p in BACKBONE_DIR.glob("*") if (p / WEIGHTS).is_file()) if BACKBONE_DIR.is_dir() else []


def _split(spec: str) -> tuple[Path, str]:
    """`NAME/CAMERA` -> (shipped weights file, `CAMERA.`); `path.safetensors` -> (path, "")."""
    if spec.endswith(".safetensors"):
        path = Path(spec)
        if not path.is_file():
            raise FileNotFoundError(f"backbone {spec!r}: no such file")
        return path, ""
    name, sep, camera = spec.partition("/")
    if not sep or not camera or name not in shipped_backbones():
        raise SpecError(f"backbone: expected NAME/CAMERA with NAME in {shipped_backbones()} or a .safetensors file, "
                        f"got {spec!r}")
    return BACKBONE_DIR / name / WEIGHTS, camera + "."


@lru_cache(maxsize=16)
def _read(path: str) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(path)


def load_backbone(spec: str) -> dict[str, torch.Tensor]:
    """The state dict of one backbone (keys as in `RGBEncoder.backbone`), copied so callers may modify it."""
    path, prefix = _split(spec)
    tensors = _read(str(path))
    out = {k[len(prefix):]: v.clone() for k, v in tensors.items() if k.startswith(prefix)}
    if not out:
        cameras = sorted({k.split(".", 1)[0] for k in tensors})
        raise SpecError(f"backbone {spec!r}: expected a camera in {cameras}, got {prefix.rstrip('.')!r}")
    return out


def backbone_fingerprint(module: torch.nn.Module) -> str:
    """sha256 over a backbone's parameters (names, shapes, float32 bytes): identifies what a feature cache holds."""
    digest = hashlib.sha256()
    for name, tensor in sorted(module.state_dict().items()):
        array = tensor.detach().float().contiguous().numpy()
        digest.update(f"{name}:{array.shape}".encode())
        digest.update(memoryview(array).cast("B"))
    return digest.hexdigest()


def backbone_files(encoder_kwargs: Mapping[str, Mapping[str, Any]]) -> dict[str, str]:
    """`{spec: sha256 of the file}` for every backbone that `encoder_kwargs` (modality or key -> options) names by
    a `.safetensors` path, for a run's key: a user's file can be rewritten under the same path, and a run trained on
    its earlier bytes must not be taken for one trained on the new. A shipped `NAME/CAMERA` is not listed: it is
    part of the code (new weights come with a commit, which every record holds), keyed by its name as before."""
    files = {}
    for options in encoder_kwargs.values():
        spec = options.get("backbone") if isinstance(options, Mapping) else None
        if isinstance(spec, str) and spec.endswith(".safetensors"):
            path, _ = _split(spec)  # a missing file: FileNotFoundError naming it
            stat = path.stat()
            files[spec] = _file_digest(str(path.resolve()), stat.st_size, stat.st_mtime_ns)
    return files


@lru_cache(maxsize=64)
def _file_digest(path: str, size: int, mtime_ns: int) -> str:
    """sha256 of a file's bytes, read once per (path, size, modification time): a bench keys hundreds of stages."""
    from ppsmm.provenance import file_sha256

    return file_sha256(Path(path))
