"""The files of a local dataset: who wrote a directory, staging leftovers, and strict local reading.

Ownership: a directory is one ppsmm wrote (and `overwrite` may replace) when its `ppsmm.json` is a JSON object
with `version` and `features` and its top level holds nothing but what `write_dataset` writes (`OWN_ENTRIES`).
An empty directory may be replaced too: nothing is lost.

Staging: a writer builds the dataset in `.<name>.staging-<pid>-<random>` beside it; the folder of a writer whose
process is gone (killed) is removed by the next write to the same dataset.

Reading: every file is checked first and the parquet files are read with lerobot's local helpers, never through
`LeRobotDataset`, which answers a missing or damaged file by downloading from the Hub; a missing or damaged file is
a one-line error naming it.
"""
from __future__ import annotations

import contextlib
import glob
import json
import os
import re
import shutil
from pathlib import Path
from typing import Any, Iterator

import numpy as np

SIDECAR = "ppsmm.json"
INFO = "meta/info.json"
OWN_ENTRIES = frozenset({SIDECAR, "meta", "data", "images", "videos", "cache"})
"""what `write_dataset` (lerobot and the sidecar) puts at a dataset's top level, and ppsmm's derived `cache/`
(`ppsmm.feature_cache`)."""


@contextlib.contextmanager
def quiet_datasets() -> Iterator[None]:
    """lerobot prints a `datasets` progress bar per saved episode; collect shows its own (tqdm) bar."""
    import datasets

    was_enabled = datasets.is_progress_bar_enabled()
    datasets.disable_progress_bars()
    try:
        yield
    finally:
        if was_enabled:
            datasets.enable_progress_bars()


def check_replaceable(root: Path) -> None:
    """Raise FileExistsError unless replacing `root` loses nothing ppsmm did not write: `root` must be an empty
    directory, or hold a ppsmm sidecar and nothing at its top level but `OWN_ENTRIES`."""
    root = Path(root)
    if not root.is_dir():
        raise FileExistsError(f"{root} is not a directory; refusing to replace it with a dataset")
    entries = sorted(p.name for p in root.iterdir())
    if not entries:
        return
    refuse = f"refusing to overwrite {root}: remove it yourself or choose another directory"
    if not _has_own_sidecar(root):
        raise FileExistsError(f"{root} is not a dataset ppsmm wrote (no valid {SIDECAR}); {refuse}")
    foreign = [name for name in entries if name not in OWN_ENTRIES]
    if foreign:
        raise FileExistsError(f"{root} holds entries ppsmm did not write {foreign}; {refuse}")


def _has_own_sidecar(root: Path) -> bool:
    try:
        sidecar = json.loads((root / SIDECAR).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    return isinstance(sidecar, dict) and "version" in sidecar and "features" in sidecar


def staging_prefix(root: Path) -> str:
    """Names of `root`'s staging folders start with this; the writer's pid and a random part follow."""
    return f".{root.name}.staging-"


def clean_staging(root: Path) -> None:
    """Remove the staging folders that killed writers of `root` left beside it; a live writer's stay.

    A writer killed between the two renames of `_swap_into_place` left `root` absent and its complete datasets
    in staging: the new one (else the old one) is moved back to `root` first, so nothing written is lost.
    """
    root = Path(root)
    if not root.parent.is_dir():
        return
    prefix = staging_prefix(root)
    for staging in sorted(root.parent.glob(glob.escape(prefix) + "*")):
        match = re.fullmatch(r"(\d+)-[^-]+", staging.name[len(prefix):])
        if staging.is_dir() and match and not _process_alive(int(match.group(1))):
            _recover(staging, root)
            shutil.rmtree(staging, ignore_errors=True)


def _process_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process
    return True


def _recover(staging: Path, root: Path) -> None:
    if root.exists():
        return
    for name in ("dataset", "old"):
        if (staging / name / SIDECAR).is_file():
            (staging / name).rename(root)
            return


def read_json(path: Path) -> dict[str, Any]:
    """A dataset's JSON object file; missing or damaged is one line naming it."""
    if not path.is_file():
        raise FileNotFoundError(f"damaged dataset: {path} is missing")
    try:
        value = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise ValueError(f"damaged dataset: {path} is not valid JSON ({err})") from err
    if not isinstance(value, dict):
        raise ValueError(f"damaged dataset: {path} must hold a JSON object, got {type(value).__name__}")
    return value


@contextlib.contextmanager
def hub_offline() -> Iterator[None]:
    """Hub access off while a local dataset is read, whatever the environment says: a second guard behind the
    local-only read path (huggingface_hub and datasets read the variable once, at import, hence the constants)."""
    import datasets.config
    import huggingface_hub.constants

    saved = {name: os.environ.get(name) for name in ("HF_HUB_OFFLINE", "HF_DATASETS_OFFLINE")}
    modules = (huggingface_hub.constants, datasets.config)
    constants = [module.HF_HUB_OFFLINE for module in modules]
    os.environ.update(HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1")
    for module in modules:
        module.HF_HUB_OFFLINE = True
    try:
        yield
    finally:
        for module, value in zip(modules, constants):
            module.HF_HUB_OFFLINE = value
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def _data_files(root: Path, info: dict[str, Any]) -> list[Path]:
    """The data parquet files the episode metadata names, each present with a readable footer."""
    import pyarrow.parquet as pq

    episodes_dir = root / "meta" / "episodes"
    meta_files = sorted(episodes_dir.glob("*/*.parquet"))
    if not meta_files:
        raise FileNotFoundError(f"damaged dataset: no episode metadata (*/*.parquet) under {episodes_dir}")
    wanted: set[tuple[int, int]] = set()
    for path in meta_files:
        table = _parquet(path, lambda p: pq.read_table(p, columns=["data/chunk_index", "data/file_index"]))
        wanted |= set(zip(table.column(0).to_pylist(), table.column(1).to_pylist()))
    files = [root / info["data_path"].format(chunk_index=c, file_index=f) for c, f in sorted(wanted)]
    rows = sum(_parquet(path, lambda p: pq.read_metadata(p).num_rows) for path in files)
    if rows != info.get("total_frames"):
        raise ValueError(f"damaged dataset: {root / 'data'} holds {rows} frames, {root / INFO} says "
                         f"{info.get('total_frames')!r}")
    return files


def _parquet(path: Path, read: Any) -> Any:
    """`read(path)` with a missing or unreadable parquet file reported as one line naming it."""
    import pyarrow

    if not path.is_file():
        raise FileNotFoundError(f"damaged dataset: {path} is missing")
    try:
        return read(path)
    except (pyarrow.ArrowException, OSError, KeyError) as err:
        raise ValueError(f"damaged dataset: {path} is not a readable parquet file (truncated?): "
                         f"{str(err).splitlines()[0] if str(err) else type(err).__name__}") from err


def read_columns(root: Path) -> dict[str, np.ndarray]:
    """Every column of the dataset as one numpy array (N, *shape), rows in global frame order."""
    info = read_json(root / INFO)
    features = info.get("features")
    if not isinstance(features, dict) or not isinstance(info.get("data_path"), str):
        raise ValueError(f"damaged dataset: {root / INFO} lacks 'features' or 'data_path'")
    parts = [_read_file(path, features) for path in _data_files(root, info)]
    columns = {k: np.concatenate([part[k] for part in parts]) for k in parts[0] if k != "task"}
    order = np.argsort(columns["index"], kind="stable")
    return {k: v[order] for k, v in columns.items()}


def _read_file(path: Path, features: dict[str, Any]) -> dict[str, np.ndarray]:
    import datasets
    from lerobot.datasets.utils import get_hf_features_from_features

    hf_features = get_hf_features_from_features(
        {k: {**ft, "shape": tuple(ft["shape"])} for k, ft in features.items()})

    def read(p: Path) -> dict[str, np.ndarray]:
        with quiet_datasets():
            table = datasets.Dataset.from_parquet(str(p), features=hf_features)
        # numpy format decodes the PNG frames to (H, W, 3) uint8 and stacks fixed-shape arrays.
        return {k: np.asarray(v) for k, v in table.with_format("numpy")[:].items()}

    try:
        return _parquet(path, read)
    except datasets.exceptions.DatasetGenerationError as err:
        raise ValueError(f"damaged dataset: {path} is not a readable parquet file (truncated?)") from err
