"""The data layer (ppsmm/data.py): a real LeRobotDataset on disk, written from synthetic episodes and read back."""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ppsmm.data import SIDECAR, Episode, clean_staging, load_dataset, write_dataset
from ppsmm.dataset_layout import feature_name, lerobot_features, sensor_key
from ppsmm.specs import SensorSpec, SpecError

SPECS = {
    "rgb/front": SensorSpec("rgb", (16, 20, 3), "uint8", 15),
    "rgb/wrist": SensorSpec("rgb", (16, 20, 3), "uint8", 15),
    "state/ee": SensorSpec("state", (4,), "float32", 15),
    "pointcloud/front": SensorSpec("pointcloud", (32, 3), "float32", 15),
    "audio/mics": SensorSpec("audio", (2, 64), "float32", 16000),
}
LENGTHS = (5, 3, 7)


def synthetic_episode(rng: np.random.Generator, steps: int, seed: int, instruction: str = "find the marble"
                      ) -> Episode:
    obs = [{k: (rng.integers(0, 256, s.shape, dtype=np.uint8) if s.dtype == "uint8"
                else rng.standard_normal(s.shape).astype(s.dtype)) for k, s in SPECS.items()}
           for _ in range(steps)]
    return Episode(obs, rng.standard_normal((steps, 4)).astype(np.float32), success=seed % 2 == 0,
                   instruction=instruction, seed=seed)


def episodes(seed: int = 0) -> list[Episode]:
    rng = np.random.default_rng(seed)
    return [synthetic_episode(rng, n, seed=i) for i, n in enumerate(LENGTHS)]


@pytest.fixture(scope="module")
def written(tmp_path_factory) -> tuple[Path, list[Episode]]:
    root = tmp_path_factory.mktemp("data") / "demos"
    eps = episodes()
    write_dataset(root, "local/test", 15, SPECS, 4, eps, meta={"task": "marble", "collect_command": "test"})
    return root, eps


def test_round_trip_is_exact(written):
    root, eps = written
    data = load_dataset(root)
    assert data.num_episodes == 3 and data.num_frames == sum(LENGTHS)
    assert set(data.obs) == set(SPECS) and data.sensor_specs == SPECS
    for key, spec in SPECS.items():
        assert data.obs[key].dtype == np.dtype(spec.dtype) and data.obs[key].shape[1:] == spec.shape
        expected = np.concatenate([np.stack([o[key] for o in ep.observations]) for ep in eps])
        np.testing.assert_array_equal(data.obs[key], expected)  # PNG is lossless; floats stay float32
    np.testing.assert_array_equal(data.actions, np.concatenate([ep.actions for ep in eps]))
    np.testing.assert_array_equal(data.episode_bounds, [[0, 5], [5, 8], [8, 15]])
    np.testing.assert_array_equal(data.frame_index[5:8], [0, 1, 2])
    np.testing.assert_array_equal(data.episode_success, [True, False, True])
    assert data.instruction == "find the marble" and data.meta["task"] == "marble"


def test_sidecar_maps_features_back(written):
    sidecar = json.loads((written[0] / SIDECAR).read_text())
    assert sidecar["version"] == 2 and sidecar["features"]["observation.images.front"] == "rgb/front"
    assert [e["seed"] for e in sidecar["episodes"]] == [0, 1, 2]


@pytest.mark.parametrize("key, feature", [
    ("rgb/front", "observation.images.front"), ("rgb/wrist", "observation.images.wrist"),
    ("state/ee", "observation.state"), ("audio/mics", "observation.audio.mics"),
    ("pointcloud/front", "observation.pointcloud.front"), ("state/joints", "observation.state.joints"),
    ("depth/front", "observation.depth.front"), ("tactile/left_finger", "observation.tactile.left_finger"),
])
def test_feature_names_follow_lerobot_and_map_back(key, feature):
    assert feature_name(key) == feature and sensor_key(feature) == key


@pytest.mark.parametrize("call, message", [
    (lambda: sensor_key("observation.rgb.front"), "'rgb/front' is stored as 'observation.images.front'"),
    (lambda: sensor_key("observation.state.ee"), "'state/ee' is stored as 'observation.state'"),
    (lambda: sensor_key("action"), "'action' is not a ppsmm sensor name"),
    (lambda: feature_name("images/front"), "modality 'images' is reserved"),
    (lambda: feature_name("rgb"), "'rgb' must look like 'modality/name'"),
    (lambda: feature_name("rgb/a/b"), "'rgb/a/b' must look like 'modality/name'"),
], ids=["old-rgb", "old-state", "action", "reserved", "no-slash", "two-slashes"])
def test_names_that_are_not_sensors_are_refused(call, message):
    with pytest.raises(SpecError, match=re.escape(message)):
        call()


def test_a_camera_that_is_not_an_image_is_refused():
    with pytest.raises(SpecError, match=re.escape("'rgb/x': a camera is stored as a lerobot image and must be "
                                                  "uint8 (H, W, 3), got float32 (8, 8, 3)")):
        lerobot_features({"rgb/x": SensorSpec("rgb", (8, 8, 3), "float32", 15)}, 2)


def test_lerobot_finds_the_cameras_and_the_robot_state(written):
    from lerobot.configs.types import FeatureType
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.datasets.utils import dataset_to_policy_features

    meta = LeRobotDatasetMetadata("local/test", root=written[0])
    assert meta.camera_keys == ["observation.images.front", "observation.images.wrist"]
    features = dataset_to_policy_features(meta.features)
    assert features["observation.images.front"].type is FeatureType.VISUAL
    assert features["observation.images.front"].shape == (3, 16, 20)  # channels first, as lerobot's policies see it
    assert features["observation.state"].type is FeatureType.STATE and features["observation.state"].shape == (4,)
    # What lerobot 0.4.4 makes of every other `observation.*` feature, whatever its shape (see dataset_layout).
    assert features["observation.audio.mics"].type is FeatureType.STATE


def test_action_chunks_pad_past_episode_end(written):
    data = load_dataset(written[0])
    chunks, valid = data.action_chunks(np.array([0, 3, 7]), horizon=4)
    assert chunks.shape == (3, 4, 4) and valid.shape == (3, 4)
    np.testing.assert_array_equal(chunks[0], data.actions[0:4])
    np.testing.assert_array_equal(valid[1], [True, True, False, False])  # episode 0 ends at row 5
    np.testing.assert_array_equal(chunks[1], data.actions[[3, 4, 4, 4]])
    np.testing.assert_array_equal(chunks[2], data.actions[[7, 7, 7, 7]])  # last frame of episode 1
    np.testing.assert_array_equal(valid[2], [True, False, False, False])


def test_observation_batch_and_stats(written):
    data = load_dataset(written[0])
    batch = data.observation(np.array([1, 9]), keys=["rgb/front", "state/ee"])
    assert batch["rgb/front"].shape == (2, 16, 20, 3) and batch["state/ee"].shape == (2, 4)
    stats = data.action_stats()
    np.testing.assert_allclose(stats["mean"], data.actions.mean(0), rtol=1e-5, atol=1e-6)
    assert stats["min"].shape == (4,) and np.all(stats["min"] <= stats["max"])
    assert data.stats("pointcloud/front")["std"].shape == (3,)  # over all axes but the last


def test_missing_key_names_it_and_the_available_ones(written):
    data = load_dataset(written[0])
    with pytest.raises(SpecError, match=r"depth/front.*it has \['audio/mics'"):
        data.require_keys(["rgb/front", "depth/front"])


def test_refuses_to_overwrite_unless_asked(written, tmp_path):
    root = tmp_path / "demos"
    write_dataset(root, "local/a", 15, SPECS, 4, episodes()[:1])
    with pytest.raises(FileExistsError, match=r"demos.*overwrite"):
        write_dataset(root, "local/a", 15, SPECS, 4, episodes()[:2])
    write_dataset(root, "local/a", 15, SPECS, 4, episodes()[:2], overwrite=True)
    assert load_dataset(root).num_episodes == 2
    assert [p.name for p in tmp_path.iterdir()] == ["demos"]  # no staging folder left behind


def test_interrupted_write_leaves_nothing(tmp_path):
    def failing():
        yield from episodes()[:2]
        raise RuntimeError("simulator crashed")

    root = tmp_path / "demos"
    with pytest.raises(RuntimeError, match="crashed"):
        write_dataset(root, "local/a", 15, SPECS, 4, failing())
    assert list(tmp_path.iterdir()) == []


def test_interrupted_overwrite_keeps_the_old_dataset(tmp_path):
    root = tmp_path / "demos"
    write_dataset(root, "local/a", 15, SPECS, 4, episodes()[:1])

    def failing():
        yield episodes()[0]
        raise RuntimeError("killed")

    with pytest.raises(RuntimeError):
        write_dataset(root, "local/a", 15, SPECS, 4, failing(), overwrite=True)
    assert load_dataset(root).num_episodes == 1


def test_bad_frame_names_key_expected_and_actual(tmp_path):
    ep = episodes()[0]
    ep.observations[2]["state/ee"] = np.zeros(4, dtype=np.float64)
    with pytest.raises(SpecError, match=r"step 2: 'state/ee' must be float32 \(4,\), got float64 \(4,\)"):
        write_dataset(tmp_path / "d", "local/a", 15, SPECS, 4, [ep])
    ep = episodes()[0]
    del ep.observations[0]["audio/mics"]
    with pytest.raises(SpecError, match="lacks \\['audio/mics'\\]"):
        write_dataset(tmp_path / "d", "local/a", 15, SPECS, 4, [ep])
    assert not (tmp_path / "d").exists()


def test_load_missing_dataset(tmp_path):
    with pytest.raises(FileNotFoundError, match="no ppsmm dataset"):
        load_dataset(tmp_path / "nothing")


# ----- strictly local loading: a damaged dataset is a one-line error naming the file, never a Hub request


class NetworkUsed(BaseException):
    """Raised by the tripwires; a BaseException so that no `except Exception` on the way can swallow it."""


@pytest.fixture
def no_network(monkeypatch) -> list[str]:
    """Hub access switched ON as a user's environment might have it, and every way out to the network a
    tripwire: the names of the entry points reached are recorded (and raise)."""
    import socket

    import huggingface_hub
    import huggingface_hub.constants
    import lerobot.datasets.lerobot_dataset as lerobot_dataset

    calls: list[str] = []

    def tripwire(name):
        def refuse(*args, **kwargs):
            calls.append(name)
            raise NetworkUsed(name)
        return refuse

    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.delenv("HF_DATASETS_OFFLINE", raising=False)
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", False)
    monkeypatch.setattr(huggingface_hub.HfApi, "list_repo_refs", tripwire("list_repo_refs"))
    monkeypatch.setattr(huggingface_hub, "snapshot_download", tripwire("snapshot_download"))
    monkeypatch.setattr(lerobot_dataset, "snapshot_download", tripwire("snapshot_download"))
    monkeypatch.setattr(socket.socket, "connect", tripwire("socket.connect"))
    return calls


def damaged_copy(written, tmp_path: Path) -> Path:
    root = tmp_path / "demos"
    shutil.copytree(written[0], root)
    return root


def data_parquet(root: Path) -> Path:
    (path,) = sorted((root / "data").glob("*/*.parquet"))
    return path


def truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


@pytest.mark.parametrize("damage, named", [
    (lambda root: (root / "meta" / "info.json").unlink(), "meta/info.json"),
    (lambda root: data_parquet(root).unlink(), "data/chunk-000/file-000.parquet"),
    (lambda root: truncate(data_parquet(root)), "data/chunk-000/file-000.parquet"),
    (lambda root: shutil.rmtree(root / "meta" / "episodes"), "meta/episodes"),
    (lambda root: (root / "meta" / "info.json").write_text("{not json"), "meta/info.json"),
], ids=["info-missing", "parquet-missing", "parquet-truncated", "episodes-missing", "info-corrupt"])
def test_damaged_dataset_is_a_one_line_error_without_network(written, tmp_path, no_network, damage, named):
    root = damaged_copy(written, tmp_path)
    damage(root)
    before = sorted(str(p.relative_to(root)) for p in root.rglob("*"))
    with pytest.raises((FileNotFoundError, ValueError)) as caught:
        load_dataset(root)
    message = str(caught.value)
    assert no_network == []
    assert str(root / named) in message and "\n" not in message
    assert sorted(str(p.relative_to(root)) for p in root.rglob("*")) == before  # nothing fetched or created
    import huggingface_hub.constants

    assert huggingface_hub.constants.HF_HUB_OFFLINE is False  # the user's setting is back after the call


def test_train_on_a_damaged_dataset_is_one_line_and_exit_2(written, tmp_path, no_network, capsys):
    from ppsmm.cli import main

    root = damaged_copy(written, tmp_path)
    (root / "meta" / "info.json").unlink()
    assert main(["train", "--task", "marble", "--method", "pps", "--data", str(root),
                 "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "meta/info.json is missing" in err
    assert no_network == []


def test_intact_dataset_loads_with_the_network_forbidden(written, no_network):
    assert load_dataset(written[0]).num_frames == sum(LENGTHS)
    assert no_network == []


# ----- overwrite replaces only what ppsmm wrote; staging folders of killed writers are cleaned


def test_overwrite_refuses_a_directory_ppsmm_did_not_write(tmp_path):
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "notes.txt").write_text("keep me")
    with pytest.raises(FileExistsError, match=r"notes is not a dataset ppsmm wrote \(no valid ppsmm.json\)"):
        write_dataset(notes, "local/a", 15, SPECS, 4, episodes()[:1], overwrite=True)
    assert (notes / "notes.txt").read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes"]  # no staging left behind


def test_overwrite_refuses_a_dataset_holding_foreign_files(tmp_path):
    root = tmp_path / "demos"
    write_dataset(root, "local/a", 15, SPECS, 4, episodes()[:1])
    (root / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match=r"entries ppsmm did not write \['notes.txt'\]"):
        write_dataset(root, "local/a", 15, SPECS, 4, episodes()[:2], overwrite=True)
    assert (root / "notes.txt").read_text() == "mine" and load_dataset(root).num_episodes == 1


def test_overwrite_accepts_an_empty_directory(tmp_path):
    (tmp_path / "demos").mkdir()
    write_dataset(tmp_path / "demos", "local/a", 15, SPECS, 4, episodes()[:1], overwrite=True)
    assert load_dataset(tmp_path / "demos").num_episodes == 1


def dead_pid() -> int:
    process = subprocess.Popen([sys.executable, "-c", "pass"])
    process.wait()
    return process.pid


def test_next_write_removes_staging_of_dead_writers_only(tmp_path):
    dead = tmp_path / f".demos.staging-{dead_pid()}-k1ll3d"
    (dead / "dataset" / "data").mkdir(parents=True)
    live = tmp_path / f".demos.staging-{os.getppid()}-al1ve0"  # pytest's parent process is running
    live.mkdir()
    other = tmp_path / f".other.staging-{dead_pid()}-n0tm1n"  # another dataset's staging: not ours to judge
    other.mkdir()
    write_dataset(tmp_path / "demos", "local/a", 15, SPECS, 4, episodes()[:1])
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["demos", live.name, other.name])


def test_staging_of_a_writer_killed_mid_swap_gives_the_dataset_back(tmp_path):
    """Killed between the two renames: the old dataset sits in staging and `root` is gone."""
    old = tmp_path / "old"
    write_dataset(old, "local/a", 15, SPECS, 4, episodes()[:1])
    staging = tmp_path / f".demos.staging-{dead_pid()}-sw4pp3"
    staging.mkdir()
    old.rename(staging / "old")
    clean_staging(tmp_path / "demos")
    assert load_dataset(tmp_path / "demos").num_episodes == 1 and not staging.exists()
