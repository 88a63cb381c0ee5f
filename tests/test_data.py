"""The data layer (ppsmm/data.py): a real LeRobotDataset on disk, written from synthetic episodes and read back."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ppsmm.data import SIDECAR, Episode, load_dataset, write_dataset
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
    assert sidecar["features"]["observation.rgb.front"] == "rgb/front"
    assert [e["seed"] for e in sidecar["episodes"]] == [0, 1, 2]
    info = json.loads((written[0] / "meta" / "info.json").read_text())
    assert info["features"]["observation.rgb.front"]["dtype"] == "image"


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
