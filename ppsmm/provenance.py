"""What produced a result: fingerprints of bases, datasets and runs, and the keys that resumable outputs carry.

A resumable output (a run directory, an evaluation's JSONL) records the key of the configuration that wrote it; a
rerun with another key is refused with the differing entries named, so two configurations are never mixed.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Mapping

import numpy as np

if TYPE_CHECKING:
    from ppsmm.data import DemoData

SHORT = 16  # hex digits shown in messages: enough to tell two fingerprints apart at a glance


class KeyMismatch(ValueError):
    """A resumable output written by another configuration; the message names what differs and how to proceed."""


def canonical(obj: Any) -> str:
    """Stable JSON of a key (sorted keys, tuples as lists)."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


KEYED_WHEN_SET = "keyed_when_set"
"""Field metadata of an option added after long runs were started: it enters keys only when it differs from its
default, so adding it leaves every earlier key (and the runs and evaluations they name) valid."""


def config_key(config: Any) -> Any:
    """A dataclass config as the plain dict keys hold: `dataclasses.asdict`, except that fields marked
    `KEYED_WHEN_SET` are left out while they equal their default (nested dataclasses alike)."""
    import dataclasses

    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        return config
    full, out = dataclasses.asdict(config), {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if f.metadata.get(KEYED_WHEN_SET) and value == _default(f):
            continue
        out[f.name] = config_key(value) if dataclasses.is_dataclass(value) else full[f.name]
    return out


def _default(f) -> Any:
    import dataclasses

    if f.default is not dataclasses.MISSING:
        return f.default
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else dataclasses.MISSING


def key_id(key: Mapping[str, Any]) -> str:
    """Short sha256 of a key: the tag every row of a resumable log carries."""
    return hashlib.sha256(canonical(key).encode()).hexdigest()[:SHORT]


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with Path(path).open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def base_fingerprint(base: Any) -> str | None:
    """The base's `fingerprint()`; None when there is no base (a proxy evaluated alone), which is then not
    checked."""
    return None if base is None else base.fingerprint()


def sighted_base(base: Any) -> list[str]:
    """The lerobot names of the sensors `base` reads beyond cameras and robot state (`dataset_layout.beyond_base`):
    [] for a blind base (or none). Such a base is used only with `--allow-sighted-base`
    (`ppsmm.bases.make_base`), and run and evaluation keys carry the list whenever it is not empty."""
    from ppsmm.dataset_layout import beyond_base, feature_name

    specs = getattr(base, "sensor_specs", None) or {}
    return [feature_name(key) for key in beyond_base(specs)]


MADE_BY = ("collect_command",)
"""metadata that says how a dataset was made, not what it holds (the command names its --out folder)."""


def data_fingerprint(data: "DemoData", made_by: bool = True) -> str:
    """sha256 over a dataset's content: its metadata, actions, episode layout and every observation array.
    Independent of where the dataset lives, so a moved copy is the same data. `made_by=False` leaves out `MADE_BY`,
    so the same episodes collected by another command (another --out) match; run keys keep it (`True`), as they
    always have."""
    meta = data.meta if made_by else {k: v for k, v in data.meta.items() if k not in MADE_BY}
    digest = hashlib.sha256(canonical(meta).encode())
    arrays = {"actions": data.actions, "episode_index": data.episode_index, "frame_index": data.frame_index,
              **{f"obs/{k}": v for k, v in data.obs.items()}}
    for name in sorted(arrays):
        array = np.ascontiguousarray(arrays[name])
        digest.update(f"{name}:{array.dtype.str}:{array.shape}".encode())
        digest.update(memoryview(array).cast("B"))
    return digest.hexdigest()


def files_fingerprint(root: Path, paths: Iterable[Path]) -> str:
    """sha256 over the names (relative to `root`) and contents of `paths`."""
    digest = hashlib.sha256()
    for path in sorted(Path(p) for p in paths):
        digest.update(f"{path.relative_to(root).as_posix()}:{file_sha256(path)}\n".encode())
    return digest.hexdigest()


def weights_fingerprint(run_dir: Path) -> str:
    """The weights a run's stages saved under `<stage>/model/` (the configs beside them follow from the key, and
    record timings that differ between identical runs)."""
    run_dir = Path(run_dir)
    return files_fingerprint(run_dir, [p for p in run_dir.glob("*/model/**/*.safetensors") if p.is_file()])


def run_fingerprint(run_dir: Path, key: Mapping[str, Any]) -> str:
    """A trained run: its training key and its weights (`weights_fingerprint`)."""
    return hashlib.sha256((canonical(key) + weights_fingerprint(run_dir)).encode()).hexdigest()


def short(value: Any) -> str:
    """A fingerprint cut to SHORT hex digits, any other value as its JSON."""
    if isinstance(value, str) and len(value) == 64 and all(c in "0123456789abcdef" for c in value):
        return value[:SHORT]
    return canonical(value)


def differences(old: Mapping[str, Any], new: Mapping[str, Any], prefix: str = "") -> list[str]:
    """`["train.steps: 30 -> 40", ...]`, descending into nested mappings so the message names the leaf."""
    out = []
    for name in sorted(set(old) | set(new)):
        a, b = old.get(name, "<absent>"), new.get(name, "<absent>")
        if isinstance(a, Mapping) and isinstance(b, Mapping):
            out += differences(a, b, f"{prefix}{name}.")
        elif canonical(a) != canonical(b):
            out.append(f"{prefix}{name}: {short(a)} -> {short(b)}")
    return out


def require_same_key(what: str, old: Mapping[str, Any], new: Mapping[str, Any], how: str) -> None:
    """Raise KeyMismatch naming every differing entry of `old` (recorded) and `new` (requested)."""
    diff = differences(old, new)
    if diff:
        raise KeyMismatch(f"{what} was written by another configuration ({'; '.join(diff)}); {how}")
