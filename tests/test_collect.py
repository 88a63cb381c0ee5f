"""`ppsmm collect` end to end on a real MuJoCo task, plus its argument handling."""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from ppsmm.cli import main
from ppsmm.collection import rollout_expert
from ppsmm.commands import collect
from ppsmm.data import SIDECAR, load_dataset
from ppsmm.overrides import parse_sets


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="ppsmm collect")
    collect.add_arguments(parser, "collect")
    return parser.parse_args(argv)


def a_task_name() -> str:
    import tasks
    from ppsmm.registry import TASKS

    names = TASKS.names()
    assert names, "no task registered by the tasks package"
    assert callable(tasks.make)
    return "marble" if "marble" in names else names[0]


def test_set_overrides_read_json_values():
    assert parse_sets(["num_marbles=2", "name=red", "lo=[0, 1]", "flag=true"]) == {
        "num_marbles": 2, "name": "red", "lo": [0, 1], "flag": True}
    with pytest.raises(ValueError, match="KEY=VALUE.*'num_marbles'"):
        parse_sets(["num_marbles"])


def test_refuses_existing_out_before_simulating(tmp_path):
    (tmp_path / "demos").mkdir()
    args = parse(["--task", "marble", "--episodes", "1", "--out", str(tmp_path / "demos")])
    with pytest.raises(FileExistsError, match="demos.*--overwrite"):
        collect.run(args)
    with pytest.raises(ValueError, match="--episodes must be an integer >= 1, got 0"):
        collect.run(parse(["--task", "x", "--episodes", "0", "--out", str(tmp_path / "new")]))


def test_collect_writes_successful_expert_demos(tmp_path, capsys):
    name = a_task_name()
    out = tmp_path / "demos"
    rc = collect.run(parse(["--task", name, "--episodes", "2", "--out", str(out), "--seed", "3"]))
    printed = capsys.readouterr().out
    assert rc == 0, printed
    assert "expert success rate:" in printed and "wrote 2 episodes" in printed

    data = load_dataset(out)
    import tasks

    task = tasks.make(name)
    assert data.num_episodes == 2 and bool(data.episode_success.all())
    assert data.sensor_specs == task.sensor_specs
    assert data.action_dim == task.action_spec.dim
    sidecar = json.loads((out / SIDECAR).read_text())
    assert sidecar["task"] == name and sidecar["attempted_seeds"][0] == 3
    assert sidecar["collect_command"].startswith(f"ppsmm collect --task {name} --episodes 2")
    for key, spec in task.sensor_specs.items():
        assert data.obs[key].dtype == np.dtype(spec.dtype) and np.all(np.isfinite(data.obs[key]))

    # A seed fully determines the episode: rolling the first stored seed out again gives the same actions.
    first_seed = sidecar["episodes"][0]["seed"]
    again = rollout_expert(task, first_seed)
    start, stop = data.episode_bounds[0]
    np.testing.assert_array_equal(again.actions, data.actions[start:stop])


@pytest.mark.parametrize("name", ["pre-phone-lift-blue", "pre-marble-cup-red"])
def test_lift_demos_record_the_expert_holding_the_object_aloft(name):
    """Lift demos go on `demo_tail_steps` steps past the success step (the object carried clear of LIFT_HEIGHT);
    cup demos end on the success step."""
    import tasks
    from tasks.objects import LIFT_HEIGHT

    task = tasks.make(name, image_size=16)
    try:
        tail = type(task).demo_tail_steps
        assert tail == (8 if "lift" in name else 0)
        full = rollout_expert(task, 3)
        aloft = task.objects["target"].pos(task.data)[2]
        task.demo_tail_steps = 0
        cut = rollout_expert(task, 3)
    finally:
        task.close()
    assert full.success and cut.success
    assert len(full.actions) == len(cut.actions) + tail
    np.testing.assert_array_equal(full.actions[:len(cut.actions)], cut.actions)  # the same episode, longer
    if tail:
        assert aloft > LIFT_HEIGHT + 0.02, f"target centre {aloft:.3f} m after the tail, lift height {LIFT_HEIGHT:.3f}"


TINY = ["--set", "image_size=16"]


@pytest.mark.parametrize("argv, message", [
    (["--task", "marble", "--episodes", "1", "--seed", "-1"], "--seed must be an integer >= 0, got -1"),
    (["--task", "marble", "--episodes", "0"], "--episodes must be an integer >= 1, got 0"),
    (["--task", "marble", "--episodes", "-3"], "--episodes must be an integer >= 1, got -3"),
    (["--task", "marble", "--episodes", "2", "--max-attempts", "1"],
     "--max-attempts must be an integer >= --episodes (2), got 1"),
    (["--task", "phone", "--episodes", "1", "--set", "num_phones=abc"], "--set num_phones: expected int, got 'abc'"),
    (["--task", "phone", "--episodes", "1", "--set", "ringing_index=abc"],
     "--set ringing_index: expected int or null, got 'abc'"),
    (["--task", "marble", "--episodes", "1", "--set", "camouflage=3"], "--set camouflage: expected true/false, got 3"),
    (["--task", "marble", "--episodes", "1", "--set", "no_such_key=1"], "--set no_such_key: unknown key"),
], ids=["seed", "episodes-0", "episodes-neg", "max-attempts", "set-int", "set-optional-int", "set-bool", "set-key"])
def test_bad_arguments_are_one_line_errors_before_any_file(tmp_path, capsys, argv, message):
    out = tmp_path / "demos"
    assert main(["collect", *argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []  # neither the dataset nor a staging folder


def test_overwrite_refuses_a_directory_that_is_not_a_dataset(tmp_path, capsys):
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "notes.txt").write_text("keep me")
    assert main(["collect", "--task", "marble", "--episodes", "1", "--out", str(notes), "--overwrite", *TINY]) == 2
    assert "is not a dataset ppsmm wrote" in capsys.readouterr().err
    assert (notes / "notes.txt").read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes"]


def test_overwrite_replaces_a_dataset_ppsmm_wrote(tmp_path):
    out = tmp_path / "demos"
    assert main(["collect", "--task", "marble", "--episodes", "1", "--out", str(out), *TINY]) == 0
    assert main(["collect", "--task", "marble", "--episodes", "2", "--out", str(out), "--overwrite", *TINY]) == 0
    assert load_dataset(out).num_episodes == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos"]


def wait_for(condition, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.1)


def test_rerun_after_kill_9_leaves_no_staging_folder(tmp_path):
    """A collection killed with SIGKILL (no cleanup code can run) mid-dataset; the next run cleans up after it."""
    out = tmp_path / "demos"
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "MUJOCO_GL": "egl"}
    victim = subprocess.Popen([sys.executable, "-m", "ppsmm.cli", "collect", "--task", "marble", "--episodes", "50",
                               "--out", str(out), *TINY], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    try:
        # Killed once lerobot has written frames of its first episode into the staging folder.
        wait_for(lambda: any(tmp_path.glob(".demos.*/dataset/images/*/*/*.png")) or victim.poll() is not None,
                 timeout=120, what="the first frames in a staging folder")
        assert victim.poll() is None, "collect ended before it could be killed"
    finally:
        victim.send_signal(signal.SIGKILL)
        victim.wait()
    assert not out.exists() and len(list(tmp_path.glob(".demos.*"))) == 1  # the staging folder

    assert main(["collect", "--task", "marble", "--episodes", "1", "--out", str(out), *TINY]) == 0
    assert load_dataset(out).num_episodes == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demos"]


@pytest.fixture(scope="module")
def small_phone(tmp_path_factory):
    """Two scripted Phone demos at 16 x 16 pixels, written by `ppsmm collect`."""
    out = tmp_path_factory.mktemp("small_phone") / "phone"
    assert main(["collect", "--task", "phone", "--episodes", "2", "--out", str(out), *TINY]) == 0
    return out


def test_lerobot_dataset_reads_a_collected_dataset_as_ppsmm_does(small_phone):
    """lerobot's own `LeRobotDataset`, offline on the local folder, sees the same cameras, frames, episodes and
    `delta_timestamps` action chunks (with the same padding past an episode's end) as ppsmm's loader."""
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from ppsmm.data import feature_name
    from ppsmm.dataset_files import hub_offline

    data = load_dataset(small_phone)
    horizon = 15
    with hub_offline():
        dataset = LeRobotDataset("ppsmm/phone", root=small_phone,
                                 delta_timestamps={"action": [t / data.fps for t in range(horizon)]})
    assert dataset.meta.camera_keys == ["observation.images.front", "observation.images.wrist"]
    assert (dataset.fps, dataset.num_episodes, dataset.num_frames) == (data.fps, 2, data.num_frames)
    assert dataset.meta.tasks.index.tolist() == [data.instruction]
    first_stop = int(data.episode_bounds[0, 1])
    rows = np.array([0, first_stop - 3, first_stop - 1, first_stop, data.num_frames - 1])
    chunks, valid = data.action_chunks(rows, horizon)
    for row, chunk, ok in zip(rows, chunks, valid):
        item = dataset[int(row)]
        assert int(item["episode_index"]) == data.episode_index[row]
        assert int(item["frame_index"]) == data.frame_index[row]
        np.testing.assert_array_equal(item["action"].numpy(), chunk)
        np.testing.assert_array_equal(item["action_is_pad"].numpy(), ~ok)
        for key, spec in data.sensor_specs.items():
            value = item[feature_name(key)]
            if spec.modality == "rgb":  # lerobot's images: float (C, H, W) in [0, 1]
                value = torch.round(value.permute(1, 2, 0) * 255).to(torch.uint8)
            np.testing.assert_array_equal(value.numpy(), data.obs[key][row])


LEROBOT_TRAIN_ACT = ["--policy.type=act", "--policy.pretrained_backbone_weights=null", "--policy.chunk_size=15",
                     "--policy.n_action_steps=8", "--policy.device=cpu", "--policy.push_to_hub=false",
                     "--dataset.repo_id=ppsmm/phone", "--num_workers=0", "--eval_freq=0"]
"""the README's `lerobot-train` command ("Training lerobot's policies on ppsmm data") but for the paths and length."""


@pytest.mark.slow  # lerobot's ACT (52M parameters) for 2 steps: ~1 min on 2 cores
def test_lerobot_trains_act_on_a_collected_dataset(small_phone, tmp_path):
    out = tmp_path / "act"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TORCH_HOME": str(tmp_path / "torch-home")}
    done = subprocess.run([sys.executable, "-m", "lerobot.scripts.lerobot_train", *LEROBOT_TRAIN_ACT,
                           f"--dataset.root={small_phone}", f"--output_dir={out}", "--steps=2", "--batch_size=2",
                           "--log_freq=1"], env=env, cwd=tmp_path, capture_output=True, text=True, timeout=540)
    log = done.stdout + done.stderr
    assert done.returncode == 0, log[-3000:]
    assert "step:2 " in log
    model = out / "checkpoints" / "000002" / "pretrained_model"
    assert (model / "model.safetensors").is_file()
    inputs = json.loads((model / "config.json").read_text())["input_features"]
    assert {k: v["type"] for k, v in inputs.items()} == {
        "observation.images.front": "VISUAL", "observation.images.wrist": "VISUAL", "observation.state": "STATE",
        "observation.audio.mics": "STATE"}
    assert not (tmp_path / "torch-home").exists()  # no backbone weights were downloaded
