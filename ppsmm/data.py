"""Demonstrations on disk as a lerobot `LeRobotDataset`, and in memory as `DemoData` (docs/design.md sec. 3, 5).

On disk: one lerobot feature per sensor stream, named by lerobot's conventions (`observation.images.front`,
`observation.state`, `observation.audio.mics`; the mapping and what lerobot makes of each: `dataset_layout`),
cameras as image features (lossless PNG frames), `action` float32 (A,), the instruction as each frame's `task`.
A sidecar `ppsmm.json` at the dataset root maps feature names back to `modality/name` keys and holds the layout
version, the sensor specs, per-episode seeds and success, and whatever the writer adds (task name, collect command).
A dataset of the previous layout is read as it is (its sidecar names its features) with a warning; `convert_dataset`
(`ppsmm convert`) rewrites it for lerobot's tools.

In memory: lerobot's per-frame reads with `delta_timestamps` cost 14-33 ms a frame (docs/design.md sec. 5), so
`load_dataset` reads every column once into numpy and cuts action chunks itself, strictly from local files (never
the Hub). Which directories `overwrite` may replace, staging folders and the strict reading: `dataset_files`.

lerobot is imported inside functions only, so the training core runs where only torch exists.
"""
from __future__ import annotations

import json
import os
import shutil
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator

import numpy as np

from ppsmm.dataset_files import (SIDECAR, check_replaceable, clean_staging, hub_offline, quiet_datasets,
                                 read_columns, read_json, staging_prefix)
from ppsmm.dataset_layout import (ACTION, BASE_MODALITIES, LAYOUT_VERSION, PREVIOUS_LAYOUTS, beyond_base,
                                  check_sidecar_names, feature_name, lerobot_features)
from ppsmm.provenance import data_fingerprint
from ppsmm.specs import SensorSpec, SpecError

SIDECAR_VERSION = LAYOUT_VERSION


@dataclass
class Episode:
    """One demonstration: `observations[t]` is seen, then `actions[t]` is taken.

    Attributes:
        observations: T dicts keyed `modality/name` holding numpy arrays of the task's sensor shapes.
        actions: (T, A) float32.
        success: whether the task's success criterion held at the end.
        instruction: the language instruction (lerobot's per-frame `task`).
        seed: the seed that determined the initial state, if any.
    """

    observations: list[dict[str, np.ndarray]]
    actions: np.ndarray
    success: bool
    instruction: str
    seed: int | None = None


def _check_frame(obs: dict[str, np.ndarray], specs: dict[str, SensorSpec], where: str) -> None:
    missing = sorted(set(specs) - set(obs))
    if missing:
        raise SpecError(f"{where}: observation lacks {missing}; it has {sorted(obs)}")
    for key, spec in specs.items():
        value = obs[key]
        if not isinstance(value, np.ndarray) or value.shape != spec.shape or value.dtype != np.dtype(spec.dtype):
            actual = (getattr(value, "shape", None), str(getattr(value, "dtype", type(value).__name__)))
            raise SpecError(f"{where}: {key!r} must be {spec.dtype} {spec.shape}, got {actual[1]} {actual[0]}")


def _episode_frames(ep: Episode, number: int, specs: dict[str, SensorSpec], action_dim: int
                    ) -> Iterator[dict[str, Any]]:
    actions = np.asarray(ep.actions, dtype=np.float32)
    if actions.ndim != 2 or actions.shape != (len(ep.observations), action_dim):
        raise SpecError(f"episode {number}: actions must be (T={len(ep.observations)}, A={action_dim}), "
                        f"got {actions.shape}")
    if len(actions) == 0:
        raise SpecError(f"episode {number}: has no steps")
    for t, obs in enumerate(ep.observations):
        _check_frame(obs, specs, f"episode {number} step {t}")
        frame = {feature_name(key): obs[key] for key in specs}
        frame[ACTION] = actions[t]
        frame["task"] = ep.instruction
        yield frame


def write_dataset(root: Path, repo_id: str, fps: int, sensor_specs: dict[str, SensorSpec], action_dim: int,
                  episodes: Iterable[Episode], overwrite: bool = False, meta: dict[str, Any] | None = None) -> Path:
    """Write `episodes` as a LeRobotDataset at `root` (offline), plus the `ppsmm.json` sidecar.

    Atomic: everything goes to a hidden staging sibling of `root`, renamed into place at the end, so a
    collection that is killed or raises leaves `root` as it was (absent, or the old dataset); the staging
    folders of killed writers are removed first.

    Args:
        overwrite: replace an existing `root`, only if ppsmm wrote it (see `check_replaceable`).
        meta: extra JSON-serialisable sidecar entries (e.g. `task`, `collect_command`).
    Returns:
        `root`.
    """
    root = Path(root)
    if root.is_symlink():  # replace the dataset the link points to, never the link itself
        root = root.resolve()
    clean_staging(root)
    if root.exists():
        if not overwrite:
            raise FileExistsError(f"dataset directory {root} already exists; pass overwrite=True (--overwrite) "
                                  "to replace it")
        check_replaceable(root)
    root.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f"{staging_prefix(root)}{os.getpid()}-", dir=root.parent))
    try:
        summary = _write_lerobot(staging / "dataset", repo_id, fps, sensor_specs, action_dim, episodes)
        sidecar = {"version": SIDECAR_VERSION, "repo_id": repo_id, "fps": fps, "action_dim": action_dim,
                   "sensor_specs": {k: s.to_dict() for k, s in sensor_specs.items()},
                   "features": {feature_name(k): k for k in sensor_specs}, **summary, **(meta or {})}
        (staging / "dataset" / SIDECAR).write_text(json.dumps(sidecar, indent=2))
        _swap_into_place(staging, root)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return root


def _write_lerobot(path: Path, repo_id: str, fps: int, specs: dict[str, SensorSpec], action_dim: int,
                   episodes: Iterable[Episode]) -> dict[str, Any]:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    summary: dict[str, list] = {"episodes": []}
    with quiet_datasets():
        dataset = LeRobotDataset.create(repo_id, fps, root=path, features=lerobot_features(specs, action_dim),
                                        use_videos=False)
        try:
            for number, ep in enumerate(episodes):
                for frame in _episode_frames(ep, number, specs, action_dim):
                    dataset.add_frame(frame)
                dataset.save_episode()
                seed = None if ep.seed is None else int(ep.seed)
                summary["episodes"].append({"seed": seed, "success": bool(ep.success),
                                            "instruction": ep.instruction, "length": len(ep.actions)})
        finally:
            dataset.finalize()
    if not summary["episodes"]:
        raise ValueError("write_dataset got no episodes; a dataset needs at least one")
    images = path / "images"  # lerobot's PNG staging folders, empty once the frames are embedded in parquet
    if images.is_dir() and not any(p.is_file() for p in images.rglob("*")):
        shutil.rmtree(images)
    return summary


def _swap_into_place(staging: Path, root: Path) -> None:
    """Rename `staging/dataset` to `root`; an old `root` is moved into `staging` first (deleted with it)."""
    if root.exists():
        check_replaceable(root)  # again: the directory may have changed during the collection
        root.rename(staging / "old")
    (staging / "dataset").rename(root)


def load_dataset(root: Path) -> "DemoData":
    """Read a dataset written by `write_dataset` (this layout or a previous one) fully into memory, strictly from
    local files. A previous layout is read as it is, with an `OldLayoutWarning` that says how to convert it.

    Raises:
        FileNotFoundError: `root`, its sidecar, `meta/info.json`, episode metadata or a data file is missing.
        ValueError: one of those files is truncated or corrupted (the message names it).
    """
    root = Path(root)
    sidecar = read_sidecar(root)
    if sidecar["version"] != SIDECAR_VERSION:
        warnings.warn(OldLayoutWarning(
            f"{root} uses the previous feature names (layout {sidecar['version']}); ppsmm reads it, but lerobot's "
            f"tools will not find its cameras or robot state: rewrite it with `ppsmm convert --data {root}`"),
            stacklevel=2)
    with hub_offline():
        data = DemoData.from_columns(read_columns(root), sidecar)
    data.root = root
    return data


# Actions are physical commands (metres, gripper targets); a magnitude past this is corruption, not a command, and
# its square in a float32 flow-matching loss (~1e12 after normalisation at most) stays far from overflow (3e38).
MAX_ABS_ACTION = 1e6


def check_actions(actions: np.ndarray, action_dim: int | None, episodes: np.ndarray, frames: np.ndarray) -> None:
    """Actions `(N, A)` of the sidecar's `action_dim`, finite and below `MAX_ABS_ACTION`; a SpecError names the
    first bad episode and frame. Training on one NaN action would otherwise finish with NaN weights."""
    if actions.ndim != 2:
        raise SpecError(f"dataset column {ACTION!r}: expected frames of shape (A,), got {actions.shape[1:]}")
    if action_dim is not None and actions.shape[1] != int(action_dim):
        raise SpecError(f"dataset column {ACTION!r}: the sidecar says action_dim {action_dim}, the data holds "
                        f"{actions.shape[1]}")
    bad = ~np.isfinite(actions) | (np.abs(actions) > MAX_ABS_ACTION)
    if bad.any():
        row, col = map(int, np.argwhere(bad)[0])
        raise SpecError(f"dataset column {ACTION!r}: episode {int(episodes[row])}, frame {int(frames[row])}, "
                        f"action[{col}] = {float(actions[row, col])!r}; expected a finite value within "
                        f"+-{MAX_ABS_ACTION:g} ({int(bad.any(1).sum())} bad frames in all)")


def read_sidecar(root: Path) -> dict[str, Any]:
    """A dataset's `ppsmm.json`, checked: a known layout version whose feature names match that layout."""
    path = Path(root) / SIDECAR
    if not path.is_file():
        raise FileNotFoundError(f"no ppsmm dataset at {root} (missing {SIDECAR}); create one with `ppsmm collect`")
    sidecar = read_json(path)
    version = sidecar.get("version")
    if version not in (SIDECAR_VERSION, *PREVIOUS_LAYOUTS):
        raise ValueError(f"{path}: version must be one of {[*PREVIOUS_LAYOUTS, SIDECAR_VERSION]}, got "
                         f"{version!r} (written by a newer ppsmm?)")
    if not isinstance(sidecar.get("features"), dict):
        raise ValueError(f"damaged dataset: {path} lacks its 'features' map")
    check_sidecar_names(sidecar["features"], version, str(path))
    return sidecar


class OldLayoutWarning(UserWarning):
    """A dataset written with the previous feature names was loaded."""


# Sidecar entries `write_dataset` derives from its arguments and episodes; everything else is carried over.
_DERIVED = frozenset({"version", "repo_id", "fps", "action_dim", "sensor_specs", "features", "episodes"})


def convert_dataset(root: Path, out: Path | None = None) -> Path:
    """Rewrite a dataset of a previous layout in the current one, at `out` or (by default) in place.

    Frames, actions, episodes (seeds, success, instructions) and every other sidecar entry are kept; the sidecar
    records `converted_from_layout`. Atomic like `write_dataset`: in place, the old dataset is replaced only once
    the new one is complete. The new sidecar differs, so `provenance.data_fingerprint` does too: a run trained on
    the old copy refuses the new one.

    Raises:
        ValueError: `root` already uses the current layout, or is damaged (the message names the file).
        FileExistsError: `out` exists.
    Returns:
        the converted dataset's directory.
    """
    root = Path(root)
    target = root if out is None else Path(out)
    version = read_sidecar(root)["version"]
    if version == SIDECAR_VERSION:
        raise ValueError(f"{root} already uses the current layout ({SIDECAR_VERSION}); nothing to convert")
    data = _source_for(root, None if out is None else target)
    meta = {k: v for k, v in data.meta.items() if k not in _DERIVED}
    return write_dataset(target, data.meta["repo_id"], data.fps, data.sensor_specs, data.action_dim,
                         _episodes_of(data), overwrite=out is None, meta={**meta, "converted_from_layout": version})


def _source_for(root: Path, out: Path | None) -> DemoData:
    """`root` loaded (an older layout without its warning) for writing a new dataset at `out`, which must not exist
    (a staging folder a killed write left is cleared first); `out` None: written in place."""
    if out is not None:
        clean_staging(out)
        if out.exists():
            raise FileExistsError(f"--out {out} already exists; choose a new directory")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", OldLayoutWarning)
        return load_dataset(root)


def base_view_dataset(root: Path, out: Path) -> tuple[Path, list[str]]:
    """Write at `out` the dataset a base should be trained on: `root`'s episodes with its cameras and robot state
    only (`dataset_layout.BASE_MODALITIES`), every other sensor left out, as a LeRobotDataset of the current layout
    (a previous layout is converted on the way). The sidecar records `base_view` and the sensors left out.

    Raises:
        ValueError: `root` is damaged, or holds no camera or state sensor to keep.
        FileExistsError: `out` exists.
    Returns:
        `out` and the sensor keys left out.
    """
    target = Path(out)
    data = _source_for(root, target)
    dropped = beyond_base(data.sensor_specs)
    kept = {k: s for k, s in data.sensor_specs.items() if k not in dropped}
    if not kept:
        raise ValueError(f"--data {root}: no sensor of modality {' or '.join(BASE_MODALITIES)} to keep; it has "
                         f"{sorted(data.sensor_specs)}")
    meta = {k: v for k, v in data.meta.items() if k not in _DERIVED}
    # The source's content fingerprint, not its path: a moved copy of the same demos gives the same dataset.
    meta.update(base_view="rgb", base_view_dropped=dropped, base_view_of=data_fingerprint(data))
    if data.meta["version"] != SIDECAR_VERSION:
        meta["converted_from_layout"] = data.meta["version"]
    written = write_dataset(target, data.meta["repo_id"], data.fps, kept, data.action_dim,
                            _episodes_of(data, list(kept)), meta=meta)
    return written, dropped


def _episodes_of(data: "DemoData", keys: list[str] | None = None) -> Iterator[Episode]:
    keys = list(data.sensor_specs) if keys is None else keys
    for number, (start, stop) in enumerate(data.episode_bounds):
        seed = data.meta["episodes"][number]["seed"]
        yield Episode([{k: data.obs[k][t] for k in keys} for t in range(start, stop)], data.actions[start:stop],
                      bool(data.episode_success[number]), data.instructions[number], seed)


class DemoData:
    """All frames of a demo dataset in memory.

    Attributes:
        obs: `modality/name` -> (N, *shape) arrays in the sensor spec's dtype (uint8 for RGB).
        actions: (N, A) float32.
        episode_index, frame_index: (N,) int64.
        episode_bounds: (E, 2) int64, [start, stop) frame rows of each episode.
        episode_success: (E,) bool.
        instructions: E strings, one per episode.
        sensor_specs: `modality/name` -> SensorSpec, from the sidecar.
        meta: the whole sidecar (task name, collect command, seeds, ...).
        root: the dataset folder `load_dataset` read (None for data built in memory).
    """

    def __init__(self, obs: dict[str, np.ndarray], actions: np.ndarray, episode_index: np.ndarray,
                 frame_index: np.ndarray, meta: dict[str, Any]):
        self.obs, self.actions, self.meta = obs, actions, meta
        self.root: Path | None = None  # the folder it was loaded from (derived caches live there), None in memory
        self.episode_index, self.frame_index = episode_index, frame_index
        self.sensor_specs = {k: SensorSpec.from_dict(d) for k, d in meta["sensor_specs"].items()}
        self.fps = int(meta["fps"])
        episodes = meta["episodes"]
        self.episode_success = np.array([e["success"] for e in episodes], dtype=bool)
        self.instructions = [e["instruction"] for e in episodes]
        starts = np.flatnonzero(np.r_[True, np.diff(episode_index) != 0])
        self.episode_bounds = np.stack([starts, np.r_[starts[1:], len(actions)]], axis=1).astype(np.int64)
        if len(self.episode_bounds) != len(episodes):
            raise ValueError(f"dataset holds {len(self.episode_bounds)} episodes but its {SIDECAR} lists "
                             f"{len(episodes)}")
        # Exclusive end row of each frame's episode, for chunk padding.
        self._episode_stop = np.repeat(self.episode_bounds[:, 1], np.diff(self.episode_bounds, axis=1)[:, 0])

    @classmethod
    def from_columns(cls, columns: dict[str, np.ndarray], meta: dict[str, Any]) -> "DemoData":
        """Restore `modality/name` keys and spec dtypes from lerobot columns; shapes must match the specs."""
        obs = {}
        for feature, key in meta["features"].items():
            spec = SensorSpec.from_dict(meta["sensor_specs"][key])
            if feature not in columns:
                raise SpecError(f"dataset lacks column {feature!r} for sensor {key!r}")
            array = columns[feature].astype(spec.dtype, copy=False)
            if array.shape[1:] != spec.shape:
                raise SpecError(f"column {feature!r}: frames must have shape {spec.shape}, got {array.shape[1:]}")
            obs[key] = array
        actions = columns[ACTION].astype(np.float32, copy=False)
        episodes, frames = columns["episode_index"].astype(np.int64), columns["frame_index"].astype(np.int64)
        check_actions(actions, meta.get("action_dim"), episodes, frames)
        return cls(obs, actions, episodes, frames, meta)

    @property
    def num_frames(self) -> int:
        return len(self.actions)

    @property
    def num_episodes(self) -> int:
        return len(self.episode_bounds)

    @property
    def action_dim(self) -> int:
        return self.actions.shape[1]

    @property
    def instruction(self) -> str:
        """The single instruction of a one-task dataset; a multi-instruction dataset raises."""
        unique = sorted(set(self.instructions))
        if len(unique) != 1:
            raise ValueError(f"dataset has {len(unique)} instructions, not one: {unique[:5]}; use .instructions")
        return unique[0]

    def require_keys(self, keys: Iterable[str]) -> None:
        """Raise SpecError naming each key a caller needs that the dataset lacks, and the keys it has."""
        missing = [k for k in keys if k not in self.obs]
        if missing:
            raise SpecError(f"dataset lacks observation keys {missing}; it has {sorted(self.obs)}")

    def observation(self, idx: np.ndarray, keys: Iterable[str] | None = None) -> dict[str, np.ndarray]:
        """Batched observations at frame rows `idx` (B,): key -> (B, *shape)."""
        keys = list(self.obs) if keys is None else list(keys)
        self.require_keys(keys)
        return {k: self.obs[k][idx] for k in keys}

    def action_chunks(self, idx: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
        """The action chunk starting at each frame row `idx` (B,).

        Returns:
            chunks (B, H, A) float32; past the episode's end the last action is repeated.
            valid (B, H) bool, False where a step is such padding.
        """
        idx = np.asarray(idx, dtype=np.int64)
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        if idx.size and (idx.min() < 0 or idx.max() >= self.num_frames):
            raise IndexError(f"frame rows must be in [0, {self.num_frames}), got [{idx.min()}, {idx.max()}]")
        steps = idx[:, None] + np.arange(horizon)[None, :]  # (B, H)
        stop = self._episode_stop[idx][:, None]
        valid = steps < stop
        return self.actions[np.minimum(steps, stop - 1)], valid

    def stats(self, key: str) -> dict[str, np.ndarray]:
        """mean/std/min/max over every axis but the last (lerobot's convention), float32 (D,)."""
        if key != ACTION:
            self.require_keys([key])
        values = (self.actions if key == ACTION else self.obs[key]).astype(np.float64)
        flat = values.reshape(-1, values.shape[-1])
        return {name: fn(flat, axis=0).astype(np.float32)
                for name, fn in (("mean", np.mean), ("std", np.std), ("min", np.min), ("max", np.max))}

    def action_stats(self) -> dict[str, np.ndarray]:
        """mean/std/min/max of the actions, each (A,)."""
        return self.stats(ACTION)

    def __repr__(self) -> str:
        keys = ", ".join(f"{k} {v.dtype}{tuple(v.shape[1:])}" for k, v in self.obs.items())
        return f"DemoData({self.num_episodes} episodes, {self.num_frames} frames, {keys})"
