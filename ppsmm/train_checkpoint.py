"""A training stage's directory on disk: its checkpoint (for resuming) and its snapshots (for the budget axis).

Resuming after `kill -9`: weights and AdamW moments are checkpointed as safetensors, each file named and tagged
with its step, and `progress.json`, the manifest naming every file of the checkpoint with its step and sha256, is
written last; older files are removed only after it. A kill therefore always leaves one complete checkpoint, and
files of different checkpoints side by side are detected on resume.

Snapshots (`TrainConfig.snapshot_steps`, the bench's budget axis): the model's weights at chosen steps, kept in
`snapshots/` beside the checkpoint with a manifest of their own (`snapshots/snapshots.json`: step, file, sha256),
written after the file and checked on load like a checkpoint.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping

import torch

from ppsmm.checkpoint import (CheckpointError, atomic_write_bytes, load_state, load_tensors, read_json,
                              save_tensors, saved_state, tensor_metadata, write_json)
from ppsmm.provenance import file_sha256

MANIFEST = "progress.json"
SNAPSHOTS = "snapshots"
SNAPSHOT_MANIFEST = "snapshots.json"


def optimizer_tensors(opt: torch.optim.Optimizer, params: list[torch.nn.Parameter]) -> dict[str, torch.Tensor]:
    out = {}
    for i, p in enumerate(params):
        for name, value in opt.state.get(p, {}).items():
            out[f"{i}.{name}"] = value if torch.is_tensor(value) else torch.tensor(value)
    return out


def restore_optimizer(opt: torch.optim.Optimizer, params: list[torch.nn.Parameter], tensors: dict) -> None:
    for key, value in tensors.items():
        i, name = key.split(".", 1)
        # Moments live beside their parameter (a resumed GPU run); AdamW keeps its `step` count on the CPU, the
        # fused AdamW beside the parameter too.
        param = params[int(i)]
        on_cpu = name == "step" and not opt.defaults.get("fused")
        opt.state[param][name] = value if on_cpu else value.to(param.device)


def checkpoint_training(model: torch.nn.Module, opt: torch.optim.Optimizer, params: list[torch.nn.Parameter],
                        progress: dict, out_dir: Path) -> None:
    """The training loop's checkpoint of `progress["step"]`: the weights and the optimizer's moments."""
    write_checkpoint(out_dir, progress, {"weights": model.state_dict(), "optimizer": optimizer_tensors(opt, params)})


def write_checkpoint(out_dir: Path, progress: dict, roles: Mapping[str, Mapping[str, torch.Tensor]]) -> None:
    """One checkpoint of `progress["step"]`: a step-named safetensors file per role (`{role: {name: tensor}}`)
    first, the manifest naming them (with `progress`) last, then the files it no longer names. A kill at any
    point leaves one complete checkpoint (`read_checkpoint` checks the files against the manifest)."""
    step = progress["step"]
    files = {}
    for role, tensors in roles.items():
        name = f"{role}-{step:07d}.safetensors"
        save_tensors(out_dir / name, tensors, metadata={"step": str(step)})
        files[role] = {"name": name, "step": step, "sha256": file_sha256(out_dir / name)}
    write_json(out_dir / MANIFEST, {**progress, "files": files})
    _remove_unlisted(out_dir, files)


def _remove_unlisted(out_dir: Path, files: dict) -> None:
    """Checkpoint files the manifest does not name: older ones, or newer ones of a checkpoint a kill cut short."""
    keep = {entry["name"] for entry in files.values()}
    for role in files:
        for path in [out_dir / f"{role}.safetensors", *out_dir.glob(f"{role}-[0-9]*.safetensors")]:
            if path.name not in keep:
                path.unlink(missing_ok=True)


def read_checkpoint(out_dir: Path, tidy: bool = True) -> tuple[dict[str, Any], dict[str, Path]]:
    """The manifest of `out_dir`'s checkpoint (without its file list) and `{role: path}` of its files, each
    checked to hold the manifest's step and sha256. `tidy`: remove the files the manifest does not name."""
    manifest = read_json(out_dir / MANIFEST)
    files = manifest.pop("files", None)
    if files is None:  # written before manifests: fixed file names, nothing to check them against
        files = {role: {"name": f"{role}.safetensors"} for role in ("weights", "optimizer")}
    else:
        for entry in files.values():
            _check_file(out_dir, entry, manifest["step"])
        if tidy:
            _remove_unlisted(out_dir, files)
    return manifest, {role: out_dir / entry["name"] for role, entry in files.items()}


def resume_training(model: torch.nn.Module, opt: torch.optim.Optimizer, params: list[torch.nn.Parameter],
                    out_dir: Path, tidy: bool = True) -> dict[str, Any]:
    """Load the checkpoint the manifest names (checked to be one consistent unit); returns the progress.
    `tidy=False` (ranks other than 0) only reads: files the manifest does not name and cut log rows stay."""
    manifest, paths = read_checkpoint(out_dir, tidy)
    load_state(model, paths["weights"])
    restore_optimizer(opt, params, load_tensors(paths["optimizer"]))
    if tidy:
        truncate_log(out_dir / "losses.jsonl", manifest["step"])
    return manifest


def _check_file(out_dir: Path, entry: dict, step: int, manifest: str = MANIFEST, what: str = "checkpoint") -> None:
    path = out_dir / entry["name"]
    if not path.is_file():
        raise CheckpointError(f"{out_dir}: {what} of step {step} lacks {entry['name']}; delete {out_dir} to "
                              "retrain this stage")
    held = tensor_metadata(path).get("step")
    if entry.get("step") != step or held != str(step):
        raise CheckpointError(f"{out_dir}: inconsistent {what}: {manifest} is of step {step} but {entry['name']} "
                              f"holds step {held} (files of different checkpoints); delete {out_dir} to retrain "
                              "this stage")
    if file_sha256(path) != entry.get("sha256"):
        raise CheckpointError(f"{out_dir}: {what} file {entry['name']} of step {step} changed after it was saved "
                              f"(its sha256 is not the one {manifest} records); delete {out_dir} to retrain this "
                              "stage")


# ----- snapshots: the weights at chosen steps (the bench's budget axis)

def _snapshot_manifest(out_dir: Path) -> dict[str, dict]:
    """`{str(step): {"name", "step", "sha256"}}` of the snapshots a stage directory holds ({} if none)."""
    path = Path(out_dir) / SNAPSHOTS / SNAPSHOT_MANIFEST
    return read_json(path) if path.is_file() else {}


def write_snapshot(model: torch.nn.Module, step: int, out_dir: Path) -> None:
    """The weights file first, then the manifest naming it (atomic each): a kill never lists a torn file. It holds
    what a save of `model` holds (`ppsmm.checkpoint.saved_state`: a low-rank task delta merged), so a snapshot loads
    into what the stage's saved model loads into."""
    folder = Path(out_dir) / SNAPSHOTS
    name = f"weights-{step:07d}.safetensors"
    save_tensors(folder / name, saved_state(model), metadata={"step": str(step)})
    manifest = _snapshot_manifest(out_dir)
    manifest[str(step)] = {"name": name, "step": step, "sha256": file_sha256(folder / name)}
    write_json(folder / SNAPSHOT_MANIFEST, manifest)


def prune_snapshots(out_dir: Path, step: int) -> None:
    """Before (re)starting at `step`: snapshots of later steps (a kill fell back past them) and files the manifest
    does not name are removed; training writes them again when it gets there."""
    folder = Path(out_dir) / SNAPSHOTS
    if not folder.is_dir():
        return
    manifest = {k: v for k, v in _snapshot_manifest(out_dir).items() if v["step"] <= step}
    write_json(folder / SNAPSHOT_MANIFEST, manifest)
    keep = {entry["name"] for entry in manifest.values()}
    for path in folder.glob("weights-[0-9]*.safetensors"):
        if path.name not in keep:
            path.unlink(missing_ok=True)


def snapshot_steps(out_dir: Path) -> list[int]:
    """The steps whose snapshots the stage directory `out_dir` (what `train` was given) holds, sorted."""
    return sorted(entry["step"] for entry in _snapshot_manifest(out_dir).values())


def load_snapshot(module: torch.nn.Module, out_dir: Path, step: int) -> torch.nn.Module:
    """Load the snapshot of `step` of the stage directory `out_dir` into `module` (built as for training), after
    checking it against its manifest (step tag and sha256). Returns `module`."""
    entry = _snapshot_manifest(out_dir).get(str(step))
    if entry is None:
        raise CheckpointError(f"{out_dir}: snapshot of step {step}: expected one of {snapshot_steps(out_dir)} "
                              f"(TrainConfig.snapshot_steps of the run), got none of step {step}")
    folder = Path(out_dir) / SNAPSHOTS
    _check_file(folder, entry, step, SNAPSHOT_MANIFEST, "snapshot")
    load_state(module, folder / entry["name"])
    return module


def truncate_log(path: Path, step: int) -> None:
    """Drop loss rows logged after the checkpoint a resumed run restarts from (they are logged again)."""
    if not path.is_file():
        return
    kept = []
    for line in path.read_text().splitlines():
        try:
            if json.loads(line)["step"] <= step:
                kept.append(line)
        except (json.JSONDecodeError, KeyError, TypeError):
            continue  # a line cut by a kill
    atomic_write_bytes(path, "".join(f"{line}\n" for line in kept).encode())
