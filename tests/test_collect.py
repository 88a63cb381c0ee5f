"""`ppsmm collect` end to end on a real MuJoCo task, plus its argument handling."""
from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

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
    args = parse(["--task", "does-not-matter", "--episodes", "1", "--out", str(tmp_path / "demos")])
    with pytest.raises(FileExistsError, match="demos.*--overwrite"):
        collect.run(args)
    with pytest.raises(ValueError, match="--episodes must be >= 1, got 0"):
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
    again = collect.rollout_expert(task, first_seed)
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
        full = collect.rollout_expert(task, 3)
        aloft = task.objects["target"].pos(task.data)[2]
        task.demo_tail_steps = 0
        cut = collect.rollout_expert(task, 3)
    finally:
        task.close()
    assert full.success and cut.success
    assert len(full.actions) == len(cut.actions) + tail
    np.testing.assert_array_equal(full.actions[:len(cut.actions)], cut.actions)  # the same episode, longer
    if tail:
        assert aloft > LIFT_HEIGHT + 0.02, f"target centre {aloft:.3f} m after the tail, lift height {LIFT_HEIGHT:.3f}"
