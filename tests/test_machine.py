"""Where a result came from: the float path an evaluation is keyed on, and the machines a bench report lists."""
import functools

import pytest

from ppsmm import evaluation, machine
from ppsmm.bases import LocalBase
from ppsmm.bench.machines import machines_section, replay_machine_note, stage_machines, train_machines
from ppsmm.policies import BaseAlone
from ppsmm.provenance import KeyMismatch


def test_the_float_path_names_the_cpu_its_flags_the_software_and_the_precision():
    path = machine.float_path("cpu")
    assert set(path) == {"cpu", "cpu_flags", "cpu_capability", "torch", "numpy", "mujoco", "device", "precision"}
    assert path["device"] == "cpu" and path["precision"] in ("fp32", "bf16") and path["cpu"]
    assert machine.host()["cores"] >= 1 and "precision" not in machine.host()
    assert machine.describe(None) == "not recorded"
    line = machine.describe({"cpu": "AMD EPYC", "cpu_capability": "AVX2", "cpu_flags": "e9d920466de2", "cores": 2,
                             "torch": "2.10.0"})
    assert line == "AMD EPYC (AVX2, flags e9d920466de2), 2 cores, torch 2.10.0"


def test_two_float_paths_compare_on_what_both_record():
    here = machine.float_path("cpu")
    assert machine.same_float_path(here, dict(here)) is True
    assert machine.same_float_path(here, {**here, "cpu_flags": "0" * 12}) is False
    assert machine.same_float_path(here, None) is None and machine.same_float_path({}, here) is None
    assert machine.same_float_path(machine.host(), here) is True  # the core count is not part of the path
    assert replay_machine_note(here, {**here, "torch": "0.0"}) == "another machine"
    assert replay_machine_note(None, here) == "recording's machine not recorded"


def test_stage_machines_count_stages_by_machine_and_kind_with_unrecorded_ones_last():
    a = {"cpu": "A", "cpu_capability": "AVX2", "cpu_flags": "1", "cores": 2, "torch": "2"}
    b = {**a, "cpu": "B"}
    records = {"train/phone/pps": {"machine": a, "seconds": 7200.0}, "eval/phone/pps": {"machine": a, "seconds": 360.0},
               "eval/phone/base": {"machine": b}, "eval/marble/base": {}, "data/phone": {"machine": a, "seconds": 36.0}}
    got = stage_machines(records)
    assert list(got) == [machine.describe(a), machine.describe(b), "not recorded"]
    assert got[machine.describe(a)] == {"stages": 3, "kinds": {"train": 1, "eval": 1, "data": 1},
                                        "hours": pytest.approx(2.11), "kind_hours": {
                                            "train": 2.0, "eval": pytest.approx(0.1), "data": pytest.approx(0.01)}}
    lines = machines_section(got)
    assert lines[0] == "## Machines"
    assert f"| {machine.describe(a)} | 3 | 2.1 | data 1 (0.0 h), eval 1 (0.1 h), train 1 (2.0 h) |" in lines
    # a summary written before the hours were kept: the counts alone
    assert f"| x | 1 |  | eval 1 |" in machines_section({"x": {"stages": 1, "kinds": {"eval": 1}}})
    assert machines_section({}) == []


def test_a_runs_machines_come_from_its_stages_counts_else_from_its_stage_record():
    a = {"cpu": "A", "cpu_capability": "AVX2", "cpu_flags": "1", "cores": 2, "torch": "2"}
    stages = {"reference": {"machines": {"m1": {"steps": 5}}}, "task": {"machines": {"m2": {}, "m1": {}}}}
    assert train_machines(stages, {"machine": a}) == ["m1", "m2"]
    assert train_machines({"reference": {"machines": None}}, {"machine": a}) == [machine.describe(a)]
    assert train_machines(None, {}) == ["not recorded"]


@pytest.fixture(scope="module")
def base_policy(tiny_base):
    import tasks

    return BaseAlone(LocalBase(tiny_base), tasks.make("phone").instruction)


def test_an_evaluation_begun_on_another_machine_is_not_resumed_on_this_one(base_policy, tmp_path, monkeypatch):
    run = functools.partial(evaluation.evaluate, "phone", base_policy, "base", seed_start=1000,
                            out=tmp_path / "eval.json", gamma=0.0, num_envs=1, task_overrides={"max_steps": 8})
    elsewhere = {**machine.float_path("cpu"), "cpu": "Another CPU", "cpu_flags": "0" * 12}
    with monkeypatch.context() as m:
        m.setattr(evaluation, "machine_of", lambda policy, device: elsewhere)
        assert run(episodes=1)["machine"] == elsewhere
    (tmp_path / "eval.json").unlink()  # as if cut off after its log's first episode
    with pytest.raises(KeyMismatch, match=r"machine\.cpu: \"Another CPU\" -> .*--restart"):
        run(episodes=2)
    result = run(episodes=2, restart=True)
    assert result["machine"] == machine.float_path("cpu") and result["episodes"] == 2


class _ServedElsewhere:
    """A policy whose base reports another machine's float path, as a served base does."""

    device, bf16 = "cpu", False

    def __init__(self, theirs):
        self.base = type("Base", (), {"machine": lambda _self: theirs})()


def test_an_evaluation_of_a_base_computed_elsewhere_is_keyed_on_that_machine_too(base_policy):
    here = machine.float_path("cpu")
    assert evaluation.machine_of(base_policy, "cpu") == here  # a base in this process adds nothing
    server = {**here, "cpu": "Server CPU", "device": "cuda:NVIDIA H100", "precision": "bf16"}
    assert evaluation.machine_of(_ServedElsewhere(server), "cpu") == {**here, "base": server}
    assert evaluation.machine_of(_ServedElsewhere(None), "cpu") == {**here, "base": "not reported"}
