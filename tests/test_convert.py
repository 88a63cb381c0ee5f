"""Datasets of the previous layout (`observation.rgb.front`, ...): read as they are, and `ppsmm convert`."""
from __future__ import annotations

import hashlib
import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from ppsmm.cli import main
from ppsmm.data import SIDECAR, OldLayoutWarning, load_dataset, write_dataset
from tests.test_data import SPECS, episodes

OLD_NAMES = {"rgb/front": "observation.rgb.front", "rgb/wrist": "observation.rgb.wrist",
             "state/ee": "observation.state.ee", "pointcloud/front": "observation.pointcloud.front",
             "audio/mics": "observation.audio.mics"}
NEW_NAMES = {"rgb/front": "observation.images.front", "rgb/wrist": "observation.images.wrist",
             "state/ee": "observation.state", "pointcloud/front": "observation.pointcloud.front",
             "audio/mics": "observation.audio.mics"}


def write_old_layout(root: Path) -> Path:
    """A dataset as the previous writer made it: lerobot features named `observation.<modality>.<name>` and a
    version-1 sidecar."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {OLD_NAMES[k]: ({"dtype": "image", "shape": s.shape, "names": ["height", "width", "channel"]}
                               if s.modality == "rgb" else {"dtype": s.dtype, "shape": s.shape, "names": None})
                for k, s in SPECS.items()}
    features["action"] = {"dtype": "float32", "shape": (4,), "names": None}
    dataset = LeRobotDataset.create("local/old", 15, root=root, features=features, use_videos=False)
    eps = episodes()[:2]
    for ep in eps:
        for obs, action in zip(ep.observations, ep.actions):
            dataset.add_frame({**{OLD_NAMES[k]: v for k, v in obs.items()}, "action": action,
                               "task": ep.instruction})
        dataset.save_episode()
    dataset.finalize()
    sidecar = {"version": 1, "repo_id": "local/old", "fps": 15, "action_dim": 4,
               "sensor_specs": {k: s.to_dict() for k, s in SPECS.items()},
               "features": {OLD_NAMES[k]: k for k in SPECS},
               "episodes": [{"seed": ep.seed, "success": ep.success, "instruction": ep.instruction,
                             "length": len(ep.actions)} for ep in eps],
               "task": "marble", "collect_command": "ppsmm collect --task marble --episodes 2 --out old"}
    (root / SIDECAR).write_text(json.dumps(sidecar))
    return root


@pytest.fixture(scope="module")
def old_dataset(tmp_path_factory) -> Path:
    return write_old_layout(tmp_path_factory.mktemp("old") / "old")


def copy_of(old_dataset: Path, tmp_path: Path) -> Path:
    import shutil

    return Path(shutil.copytree(old_dataset, tmp_path / "old"))


def tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def load_quietly(root: Path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a converted dataset loads without the old-layout warning
        return load_dataset(root)


def assert_same_content(data, expected) -> None:
    assert data.sensor_specs == SPECS and data.num_episodes == 2
    for key in SPECS:
        np.testing.assert_array_equal(data.obs[key], expected.obs[key])
    np.testing.assert_array_equal(data.actions, expected.actions)
    np.testing.assert_array_equal(data.episode_bounds, expected.episode_bounds)
    np.testing.assert_array_equal(data.episode_success, expected.episode_success)
    assert data.instructions == expected.instructions
    assert [e["seed"] for e in data.meta["episodes"]] == [e["seed"] for e in expected.meta["episodes"]]


def test_old_layout_is_read_as_it_is_with_a_warning_naming_convert(old_dataset):
    with pytest.warns(OldLayoutWarning, match=f"ppsmm convert --data {old_dataset}"):
        data = load_dataset(old_dataset)
    eps = episodes()[:2]
    for key in SPECS:
        np.testing.assert_array_equal(data.obs[key], np.concatenate([[o[key] for o in ep.observations]
                                                                     for ep in eps]))
    assert data.sensor_specs == SPECS and data.meta["task"] == "marble"


def test_new_datasets_use_lerobot_names(tmp_path):
    root = write_dataset(tmp_path / "new", "local/new", 15, SPECS, 4, episodes()[:1])
    info = json.loads((root / "meta" / "info.json").read_text())
    assert {name: info["features"][name]["dtype"] for name in NEW_NAMES.values()} == {
        "observation.images.front": "image", "observation.images.wrist": "image", "observation.state": "float32",
        "observation.pointcloud.front": "float32", "observation.audio.mics": "float32"}
    assert json.loads((root / SIDECAR).read_text())["features"] == {v: k for k, v in NEW_NAMES.items()}


def test_convert_in_place_rewrites_names_and_keeps_everything_else(old_dataset, tmp_path, capsys):
    root = copy_of(old_dataset, tmp_path)
    with pytest.warns(OldLayoutWarning):
        before = load_dataset(root)
    assert main(["convert", "--data", str(root)]) == 0
    assert "from layout 1 to layout 2" in capsys.readouterr().out
    after = load_quietly(root)
    assert_same_content(after, before)
    sidecar = json.loads((root / SIDECAR).read_text())
    assert sidecar["version"] == 2 and sidecar["features"] == {v: k for k, v in NEW_NAMES.items()}
    assert sidecar["task"] == "marble" and sidecar["collect_command"] == before.meta["collect_command"]
    assert sidecar["converted_from_layout"] == 1
    info = json.loads((root / "meta" / "info.json").read_text())
    assert not (set(OLD_NAMES.values()) - set(NEW_NAMES.values())) & set(info["features"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old"]  # no staging folder left

    assert main(["convert", "--data", str(root)]) == 0  # a second run has nothing to do
    assert "nothing to do" in capsys.readouterr().out


def test_convert_to_out_leaves_the_old_dataset_untouched(old_dataset, tmp_path):
    root = copy_of(old_dataset, tmp_path)
    digest = tree_digest(root)
    assert main(["convert", "--data", str(root), "--out", str(tmp_path / "new")]) == 0
    assert tree_digest(root) == digest
    with pytest.warns(OldLayoutWarning):
        before = load_dataset(root)
    assert_same_content(load_quietly(tmp_path / "new"), before)


def test_convert_in_place_refuses_a_dataset_with_foreign_files_and_loses_nothing(old_dataset, tmp_path, capsys):
    root = copy_of(old_dataset, tmp_path)
    (root / "notes.txt").write_text("mine")
    digest = tree_digest(root)
    assert main(["convert", "--data", str(root)]) == 2
    err = capsys.readouterr().err
    assert "entries ppsmm did not write ['notes.txt']" in err and err.count("\n") == 1
    assert tree_digest(root) == digest and sorted(p.name for p in tmp_path.iterdir()) == ["old"]


@pytest.mark.parametrize("case, message", [
    ("out-exists", "--out {tmp}/taken already exists; choose a new directory"),
    ("missing", "no ppsmm dataset at {tmp}/nothing"),
    ("current-to-out", "{tmp}/new already uses the current layout (2); nothing to convert"),
    ("damaged-names", "damaged dataset: {tmp}/old/ppsmm.json maps feature 'observation.images.front' to 'rgb/front'; "
                      "layout 1 names it 'observation.rgb.front'"),
])
def test_convert_errors_are_one_line_exit_2(old_dataset, tmp_path, capsys, case, message):
    root = copy_of(old_dataset, tmp_path)
    (tmp_path / "taken").mkdir()
    write_dataset(tmp_path / "new", "local/new", 15, SPECS, 4, episodes()[:1])
    if case == "damaged-names":  # a version-1 sidecar that names its features in the new way
        sidecar = json.loads((root / SIDECAR).read_text())
        sidecar["features"] = {v: k for k, v in NEW_NAMES.items()}
        (root / SIDECAR).write_text(json.dumps(sidecar))
    argv = {"out-exists": ["--data", str(root), "--out", str(tmp_path / "taken")],
            "missing": ["--data", str(tmp_path / "nothing")],
            "current-to-out": ["--data", str(tmp_path / "new"), "--out", str(tmp_path / "other")],
            "damaged-names": ["--data", str(root)]}[case]
    digest = tree_digest(root)
    assert main(["convert", *argv]) == 2
    err = capsys.readouterr().err
    assert message.format(tmp=tmp_path) in err and err.count("\n") == 1
    assert tree_digest(root) == digest and not (tmp_path / "other").exists()
