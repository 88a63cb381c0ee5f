"""A run directory's `run.json`: the key of what trained it, checked before a rerun resumes it and when it is loaded.

The key holds everything the trained weights depend on (method, task, data fingerprint, training and proxy
configs, the base's fingerprint); the record adds what is needed to load the run again (its plugins) and the
run's own fingerprint (its key and saved models), which evaluations carry in their keys.

Under torchrun (`ppsmm.distributed`) every rank calls these functions; rank 0 alone writes `run.json` and removes
run directories, the other ranks wait for it at a barrier and read what it wrote.
"""
from __future__ import annotations

import dataclasses
import os
import shutil
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, Mapping

from ppsmm import distributed
from ppsmm.backbones import backbone_files
from ppsmm.checkpoint import CheckpointError, read_json, write_json
from ppsmm.plugins import load_plugins, loaded_plugins
from ppsmm.train_checkpoint import MANIFEST
from ppsmm.provenance import (base_fingerprint, file_sha256, config_key, data_fingerprint, differences, key_id,
                              require_same_key, run_fingerprint, short, sighted_base)
from ppsmm.specs import SpecError

if TYPE_CHECKING:
    from ppsmm.methods.context import RunContext

RUN_JSON = "run.json"
HOW = "use a new --out, or --restart to discard the old run"
# How often a run saves and logs does not change what it learns, so these may differ on resume.
UNKEYED_TRAIN = ("checkpoint_every", "log_every")


STAGE_CONFIG = "config.json"


def stage_done(model_dir: Path) -> bool:
    """A stage is finished once its `config.json` exists (it is always written last)."""
    return (Path(model_dir) / STAGE_CONFIG).exists()


def weight_digests(root: Path, pattern: str = "**/*.safetensors") -> dict[str, str]:
    """`{path relative to root: sha256}` of the weights files under `root` matching `pattern`."""
    root = Path(root)
    return {p.relative_to(root).as_posix(): file_sha256(p) for p in sorted(root.glob(pattern)) if p.is_file()}


def changed_weights(root: Path, recorded: Mapping[str, str], pattern: str = "**/*.safetensors") -> list[str]:
    """The files (relative to `root`) whose digest differs from `recorded`, or that were added or removed."""
    now = weight_digests(root, pattern)
    return sorted(name for name in set(now) | set(recorded) if now.get(name) != recorded.get(name))


def finished_stage(model_dir: Path) -> bool:
    """`stage_done`, and its weights are the ones saved (the digests its config records, `meta.weights`), before a
    rerun skips it: a corrupted or replaced file is a CheckpointError naming it, never a stage taken as good."""
    model_dir = Path(model_dir)
    if not stage_done(model_dir):
        return False
    recorded = read_json(model_dir / STAGE_CONFIG).get("meta", {}).get("weights")
    changed = [] if recorded is None else changed_weights(model_dir, recorded)
    if changed:
        raise CheckpointError(f"stage {model_dir.parent}: {model_dir / changed[0]} is not the file training saved "
                              f"(its sha256 differs from the one in {model_dir / STAGE_CONFIG}); retrain with "
                              "--restart")
    return True


def train_key(method_name: str, ctx: "RunContext", method_config: Any) -> dict[str, Any]:
    """Everything the trained weights depend on: the method and its own config (`Method.Config`), the data, the
    training, proxy and augmentation configs every method shares, and the base."""
    train = {k: v for k, v in config_key(ctx.train).items() if k not in UNKEYED_TRAIN}
    # A base let through by --allow-sighted-base is keyed by what it sees (only then, so earlier keys hold).
    sighted = sighted_base(ctx.base)
    # Backbones given as files are keyed by their bytes (only then, so earlier keys hold).
    files = backbone_files(ctx.proxy.encoder_kwargs or {})
    return {"method": method_name, "task": ctx.task, "data": data_fingerprint(ctx.data), "train": train,
            "proxy": ctx.proxy.to_dict(), "base": base_fingerprint(ctx.base), "augment": config_key(ctx.augment),
            "method_config": config_key(method_config), **({"sighted_base": sighted} if sighted else {}),
            **({"backbone_files": files} if files else {})}


def _legacy_key(old: Mapping[str, Any]) -> dict[str, Any]:
    """The part of the key a run.json from before keys recorded."""
    train = {k: v for k, v in old.get("train", {}).items() if k not in UNKEYED_TRAIN}
    return {"method": old.get("method"), "task": old.get("task"), "train": train, "proxy": old.get("proxy")}


def check_run_dir(run_dir: Path, key: Mapping[str, Any]) -> None:
    """Refuse, before anything is written, a run dir that is not a run or holds a run of another key."""
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise ValueError(f"--out {run_dir}: expected a run directory, got an existing file")
    if not (run_dir / RUN_JSON).is_file():
        if run_dir.is_dir() and any(run_dir.iterdir()):
            raise ValueError(f"--out {run_dir}: expected a new or a ppsmm run directory, got a non-empty folder "
                             f"without {RUN_JSON}; choose a new --out")
        return
    old = read_json(run_dir / RUN_JSON)
    recorded = old.get("key") or _legacy_key(old)
    require_same_key(f"run dir {run_dir}", recorded, {k: key.get(k) for k in recorded}, HOW)


def key_differences(run_dir: Path, key: Mapping[str, Any]) -> list[str]:
    """What differs between the run recorded in `run_dir` and `key` (`["train.steps: 30 -> 40", ...]`, compared as
    `check_run_dir` compares, so a config field left at its unkeyed default is no difference); [] for the same run
    or no run at all."""
    if not (Path(run_dir) / RUN_JSON).is_file():
        return []
    old = read_json(Path(run_dir) / RUN_JSON)
    recorded = old.get("key") or _legacy_key(old)
    return differences(recorded, {k: key.get(k) for k in recorded})


# What a run adopting another run's stage may differ in: the method's name, and the snapshots the other run keeps
# for the budget axis (saving a copy of the weights at a step does not change what the stage learns).
ADOPTION_FREE = ("method", "train.snapshot_steps")


def adoptable(donor_run: Path, stage: str, key: Mapping[str, Any]) -> bool:
    """Whether `donor_run` holds a finished `stage` trained under `key` (up to `ADOPTION_FREE`): the stage a run
    of `key` would train is then this one, byte for byte in expectation (same code, inputs and seeds)."""
    donor_run = Path(donor_run)
    if not stage_done(donor_run / stage / "model") or not (donor_run / RUN_JSON).is_file():
        return False
    recorded = read_json(donor_run / RUN_JSON).get("key")
    return recorded is not None and not differences(_without(recorded, ADOPTION_FREE), _without(key, ADOPTION_FREE))


def _without(key: Mapping[str, Any], paths: tuple[str, ...]) -> dict[str, Any]:
    """`key` without the entries `paths` name (`"method"`, or `"train.snapshot_steps"` one level down)."""
    out = dict(key)
    for path in paths:
        head, _, leaf = path.partition(".")
        if not leaf:
            out.pop(head, None)
        elif isinstance(out.get(head), Mapping):
            out[head] = {k: v for k, v in out[head].items() if k != leaf}
    return out


def adopt_stage(donor_run: Path, stage: str, run_dir: Path) -> None:
    """Copy `donor_run`'s finished `stage/model` into `run_dir` (unless that stage is finished there already):
    copied beside and renamed into place, so a kill mid-copy leaves no half stage that looks finished. Rank 0
    copies; every rank returns once it is there."""
    target = Path(run_dir) / stage / "model"
    if distributed.is_writer() and not stage_done(target):
        partial = target.with_name("model.adopting")
        shutil.rmtree(partial, ignore_errors=True)
        shutil.copytree(Path(donor_run) / stage / "model", partial)
        shutil.rmtree(target, ignore_errors=True)
        os.replace(partial, target)
        print(f"[ppsmm] {run_dir.name}/{stage}: adopted from {Path(donor_run).name}'s run (same key)")
    distributed.barrier()


def set_aside(run_dir: Path) -> Path:
    """Move a run directory (or an evaluation's file) out of the way (`<name>.superseded-<time>` beside it)
    instead of deleting it: trained or measured work is never lost to a changed configuration. Returns the new
    path."""
    run_dir = Path(run_dir)
    target = run_dir.with_name(f"{run_dir.name}.superseded-{time.strftime('%Y%m%d-%H%M%S')}")
    os.replace(run_dir, target)
    return target


def discard_run(run_dir: Path) -> None:
    """Remove a run directory ppsmm wrote (recognised by its run.json); anything else is left alone."""
    if (Path(run_dir) / RUN_JSON).is_file():
        shutil.rmtree(run_dir)


def remove_if_untrained(run_dir: Path, new_run: bool = False) -> None:
    """After a failed start: a run dir holding only run.json (and empty folders) is removed, and so is a run this
    command began (`new_run`) that holds no training checkpoint and no finished stage yet (only what a rerun
    computes again, e.g. the base's cached trajectories), so a bad configuration that fails when a model is built
    or its first step runs leaves no run behind to refuse the corrected command. Trained work is always kept.
    Rank 0 only (no barrier: a rank that failed cannot count on the others reaching one)."""
    if not distributed.is_writer() or not Path(run_dir).is_dir():
        return
    run_dir = Path(run_dir)
    files = [p for p in run_dir.rglob("*") if p.is_file()]
    trained = any(p.name in (MANIFEST, STAGE_CONFIG) and p.parent != run_dir for p in files)
    if [p.name for p in files] == [RUN_JSON] or (new_run and not trained):
        shutil.rmtree(run_dir)


def start_run(ctx: "RunContext", key: Mapping[str, Any], record: Mapping[str, Any]) -> None:
    """Write run.json with status `training` (the run knows its method, task, key and plugins). Under torchrun
    rank 0 writes it once every rank has checked the run dir (`check_run_dir`), and every rank returns once it
    exists."""
    distributed.barrier()  # no rank still reads the run.json of an earlier start while rank 0 replaces it
    if distributed.is_writer():
        ctx.run_dir.mkdir(parents=True, exist_ok=True)
        write_json(ctx.run_dir / RUN_JSON, {**record, "method": key["method"], "task": ctx.task,
                                            "train": dataclasses.asdict(ctx.train), "proxy": ctx.proxy.to_dict(),
                                            "method_config": key.get("method_config", {}),
                                            "key": dict(key), "key_id": key_id(key), "plugins": loaded_plugins(),
                                            "status": "training"})
    distributed.barrier()


RUN_WEIGHTS = "*/model/**/*.safetensors"
"""The weights a run's fingerprint covers (`ppsmm.provenance.weights_fingerprint`)."""


def verify_done(run_dir: Path, key: Mapping[str, Any]) -> None:
    """A finished run's weights are still the ones it recorded (`run.json`'s `weights` digests, else its
    fingerprint): a CheckpointError naming the changed file otherwise, so a rerun never records a corrupted run
    as good. `run.json` is left as it was either way."""
    run_dir = Path(run_dir)
    info = read_json(run_dir / RUN_JSON)
    if info.get("weights") is not None:
        changed = changed_weights(run_dir, info["weights"], RUN_WEIGHTS)
        if changed:
            raise CheckpointError(f"run {run_dir}: {run_dir / changed[0]} changed after training (its sha256 is not "
                                  f"the one {run_dir / RUN_JSON} records); retrain with --restart")
    elif info.get("fingerprint") not in (None, run_fingerprint(run_dir, info.get("key") or key)):
        raise CheckpointError(f"run {run_dir}: its model files changed after training (fingerprint "
                              f"{short(info['fingerprint'])} recorded); retrain with --restart")


def is_done(run_dir: Path) -> bool:
    """Whether `run_dir` holds a run whose training finished (its `run.json` says so)."""
    path = Path(run_dir) / RUN_JSON
    return path.is_file() and read_json(path).get("status") == "done"


def finish_run(run_dir: Path, train_seconds: float) -> dict[str, Any]:
    """Mark the run done and record its fingerprint; returns the record (under torchrun: rank 0 writes it, every
    rank returns what rank 0 wrote)."""
    distributed.barrier()  # every rank's training has finished
    if distributed.is_writer():
        info = read_json(Path(run_dir) / RUN_JSON)
        info.update(status="done", train_seconds=train_seconds, fingerprint=run_fingerprint(run_dir, info["key"]),
                    weights=weight_digests(run_dir, RUN_WEIGHTS))
        write_json(Path(run_dir) / RUN_JSON, info)
    distributed.barrier()
    return read_json(Path(run_dir) / RUN_JSON)


def check_loadable(run_dir: Path, info: dict[str, Any], base: Any, task: str | None,
                   allow_other_base: bool) -> None:
    """Before a run is loaded: finished, of `task`, its plugins importable, trained against `base`, its model
    files as training left them. Sets `info["fingerprint"]` (computed for a run from before fingerprints)."""
    if info.get("status") != "done":
        raise CheckpointError(f"run {run_dir}: training has not finished (status {info.get('status')!r})")
    missing = [k for k in ("method", "task", "instruction") if k not in info]
    if missing:
        raise CheckpointError(f"run {run_dir}: {run_dir / RUN_JSON} lacks {missing} (damaged, or not written by "
                              "ppsmm train); retrain it")
    if task is not None and info["task"] != task:
        raise SpecError(f"run {run_dir}: trained for task {info['task']!r}, got --task {task!r}")
    load_plugins(info.get("plugins", []), needed_by=f"run {run_dir}")
    _check_base(run_dir, info.get("key", {}).get("base"), base, allow_other_base)
    now = run_fingerprint(run_dir, info.get("key") or _legacy_key(info))
    if info.get("fingerprint") not in (None, now):
        raise CheckpointError(f"run {run_dir}: its model files changed after training (fingerprint "
                              f"{short(info['fingerprint'])} recorded, {short(now)} now); retrain it")
    info["fingerprint"] = now


def _check_base(run_dir: Path, recorded: str | None, base: Any, allow_other_base: bool) -> None:
    current = base_fingerprint(base)
    if recorded is None or current is None or recorded == current or allow_other_base:
        return
    raise SpecError(f"run {run_dir}: trained against base {short(recorded)}, got base {short(current)} "
                    f"({getattr(base, 'source', type(base).__name__)}); pass the run's base with --base, or "
                    "--allow-other-base to steer this one anyway")
