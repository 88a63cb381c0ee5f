"""Two processes on one bench folder split its plan: each takes the first stage that neither it nor anything it needs
runs elsewhere (`ppsmm.bench.sharing`), and a second whole run of the same configuration joins the first."""
from __future__ import annotations

import threading
from pathlib import Path

import pytest

from ppsmm.bench.ledger import Ledger
from ppsmm.bench.sharing import TaskLocks, closure, shared_order
from ppsmm.bench.stage_graph import dependencies, run_grouped
from ppsmm.output_lock import OutputBusy, holder_note, output_lock

PLAN = ["data/phone", "train/phone/pps", "eval/phone/pps", "grasps/phone/pps", "train/phone/specialist",
        "eval/phone/specialist", "eval/phone/base"]


def _order(running: set[str], plan=PLAN, **kwargs) -> list[str]:
    stages = [(n, None) for n in plan]
    return [n for n, _ in shared_order(stages, dependencies(plan), running.__contains__, **kwargs)]


def test_needs_are_followed_through():
    needed = closure(dependencies(PLAN))
    assert needed("grasps/phone/pps") == {"data/phone", "train/phone/pps", "eval/phone/pps"}
    assert needed("data/phone") == frozenset()


def test_alone_a_process_keeps_the_plan_order():
    assert _order(set()) == PLAN


def test_what_another_process_runs_and_what_needs_it_come_last():
    # another process trains PPS: this one goes on with the Specialist and the base, then comes back
    said: list[str] = []
    running = {"train/phone/pps"}
    order = []
    stages = [(n, None) for n in PLAN]
    for name, _ in shared_order(stages, dependencies(PLAN), running.__contains__, say=said.append,
                                sleep=lambda s: pytest.fail("nothing should wait: free stages were left")):
        order.append(name)
        if name == "eval/phone/base":
            running.clear()  # the other process finished PPS's training
    assert order == ["data/phone", "train/phone/specialist", "eval/phone/specialist", "eval/phone/base",
                     "train/phone/pps", "eval/phone/pps", "grasps/phone/pps"]
    assert "[bench] grasps/phone/pps: later, another process runs train/phone/pps" in said
    assert len([s for s in said if s.startswith("[bench] eval/phone/pps")]) == 1  # said once per stage


def test_each_runs_readers_follow_its_training_so_a_finished_group_needs_its_folder_no_more():
    # The plan puts the budget axis, robustness rows and grasp studies at its end, where they would read every run
    # again: a folder lost before then would retrain them all. Grouped, each follows its run's training.
    plan = ["data/phone", "train/phone/pps", "eval/phone/pps", "train/phone/lora-mm", "eval/phone/lora-mm",
            "eval/phone/base-perturbed", "eval/phone/pps-perturbed", "eval/phone/lora-mm-perturbed",
            "eval/phone/pps@1000", "eval/phone/lora-mm@1000", "grasps/phone/base", "grasps/phone/pps@1000",
            "grasps/phone/lora-mm@1000", "probe/phone/pps"]
    assert run_grouped(plan, dependencies(plan)) == [
        "data/phone", "train/phone/pps", "eval/phone/pps", "eval/phone/pps-perturbed", "eval/phone/pps@1000",
        "grasps/phone/pps@1000", "train/phone/lora-mm", "eval/phone/lora-mm", "eval/phone/lora-mm-perturbed",
        "eval/phone/lora-mm@1000", "grasps/phone/lora-mm@1000",
        "eval/phone/base-perturbed", "grasps/phone/base",  # they read no run: in place
        "probe/phone/pps"]  # a kind the graph does not know waits on every stage before it: in place
    # A stage reading two runs follows the later one's training, after the stages it needs.
    two = ["data/phone", "train/phone/pps", "train/phone/pps-no-tune", "eval/phone/pps-no-tune",
           "eval/phone/pps@1000"]
    assert run_grouped(two, dependencies(two)) == two[:2] + ["eval/phone/pps@1000", *two[2:4]]
    # A partial plan (`--only`) is ordered among its own stages: what it does not run is not added.
    only = ["eval/phone/pps", "grasps/phone/pps@1000", "eval/phone/pps@1000"]
    assert run_grouped(only, dependencies(plan)) == ["eval/phone/pps", "eval/phone/pps@1000", "grasps/phone/pps@1000"]


def test_when_every_stage_left_waits_it_polls_and_says_so_once():
    running, sleeps, said = {"train/phone/pps"}, [], []

    def sleep(seconds: float) -> None:
        sleeps.append(seconds)
        if len(sleeps) == 3:
            running.clear()

    plan = ["data/phone", "train/phone/pps", "eval/phone/pps"]
    assert _order(running, plan, sleep=sleep, say=said.append, poll_s=7) == plan
    assert sleeps == [7, 7, 7]
    assert [s for s in said if "stages left wait on" in s] == [
        "[bench] the 2 stages left wait on train/phone/pps (another process); looking again every 7 s"]


def test_the_order_reads_real_stage_locks(tmp_path: Path):
    """A stage held through the ledger by another worker is left for later, then taken and found done."""
    ledger, held, release = Ledger(tmp_path), threading.Event(), threading.Event()
    worker = threading.Thread(target=lambda: Ledger(tmp_path).run(
        "train/phone/pps", "k", lambda: (held.set(), release.wait(10), {"by": "worker"})[-1]))
    worker.start()
    assert held.wait(10)
    order = []
    stages = [(n, None) for n in PLAN]
    for name, _ in shared_order(stages, dependencies(PLAN), ledger.running, sleep=lambda s: None, say=lambda s: 0):
        order.append(name)
        if name == "eval/phone/base":
            release.set()
            worker.join(10)
    assert order.index("train/phone/specialist") < order.index("train/phone/pps")
    assert ledger.run("train/phone/pps", "k", lambda: pytest.fail("ran twice")) == {"by": "worker"}


def _locks(out: Path, *setting: str) -> TaskLocks:
    """What a whole `ppsmm bench --tasks phone [setting] --out OUT` run takes of the folder."""
    import argparse

    from ppsmm.commands.bench import add_arguments, build_config, run_note

    parser = argparse.ArgumentParser()
    add_arguments(parser, "bench")
    args = parser.parse_args(["--tasks", "phone", "--out", str(out), "--demos", "1", *setting])
    return TaskLocks(out, build_config(args).tasks, run_note(build_config(args), args.base))


def test_a_second_whole_run_of_the_same_configuration_joins_and_another_is_refused(tmp_path: Path, capsys):
    out = tmp_path / "bench"
    with _locks(out) as first:
        assert first.joined == []  # the first run holds the task and says what it runs
        assert holder_note(out / "task-phone")["bench_config"]["demos"] == 1
        with _locks(out) as second:
            assert second.joined == ["phone"]
        assert "[bench] task 'phone': joining pid" in capsys.readouterr().out
        with pytest.raises(OutputBusy) as err, _locks(out, "--episodes", "7"):
            pass
        assert "bench task 'phone' in --out" in str(err.value) and "episodes: " in str(err.value)
        assert "-> 7" in str(err.value)
    with _locks(out, "--episodes", "7") as later:  # released with its holder: the next run holds it again
        assert later.joined == []


def test_a_holder_that_recorded_no_configuration_is_not_joined(tmp_path: Path):
    out = tmp_path / "bench"
    with output_lock(out / "task-phone"), pytest.raises(OutputBusy, match="no configuration"), _locks(out):
        pass
    assert holder_note(out / "task-phone") == {}


def test_a_joined_run_holds_the_task_once_the_run_it_joined_has_ended(tmp_path: Path, capsys):
    out = tmp_path / "bench"
    with _locks(out) as first, _locks(out) as second:
        assert first.joined == [] and second.joined == ["phone"]
        second.take_over()  # its holder still runs: nothing to take
        assert second.joined == ["phone"]
        first.__exit__(None, None, None)  # the run it joined ends
        second.take_over()
        assert second.joined == [] and "this one holds it now" in capsys.readouterr().out
        with pytest.raises(OutputBusy, match="another configuration"), _locks(out, "--episodes", "7"):
            pass  # refused again, as by the first


@pytest.mark.slow
def test_two_whole_runs_of_one_bench_split_its_stages_and_record_each_once(tiny_base, tmp_path: Path):
    """Two `ppsmm bench` commands of one configuration started together: both finish, every planned stage is
    recorded once, and the second joined the first rather than being refused."""
    import json
    import os
    import subprocess
    import sys

    from tests.test_bench import bench_args

    out = tmp_path / "bench"
    cmd = [sys.executable, "-m", "ppsmm.cli", *bench_args(out, tiny_base)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)]
    procs.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env))
    logs = [p.communicate(timeout=900)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], logs
    assert any("joining pid" in log for log in logs), logs
    summary = json.loads((out / "summary.json").read_text())
    assert summary["pending"] == [] and summary["errors"] == {}
    ran = [[line.rsplit(": ", 1)[1] for line in log.splitlines() if line.startswith("[bench] stage ")] for log in logs]
    assert all(len(r) == len(set(r)) for r in ran)  # each takes every stage once (most found done)
    records = [json.loads(p.read_text()) for p in (out / "stages").glob("*.json")]
    assert records and all(r["attempts"] == 1 for r in records)  # no stage was run by both
    assert "later, another process runs" in "".join(logs)  # the joiner left the holder's stages for later


def test_the_summary_counts_the_commits_the_stages_ran_at():
    from ppsmm.bench.report import _commits_text
    from ppsmm.bench.summary import stage_commits

    records = {"data/phone": {"result": {"episodes": 2}}, "train/phone/pps": {"result": {"commit": "b" * 40}},
               "eval/phone/pps": {"result": {"commit": "a" * 40}}, "eval/phone/base": {"result": {"commit": "a" * 40}},
               "latency/phone/pps": {"result": [1, 2]}}
    assert stage_commits(records) == {"a" * 40: 2, "b" * 40: 1}
    assert _commits_text({"stage_commits": stage_commits(records)}) == ": 2 at `aaaaaaa`, 1 at `bbbbbbb`"
    assert _commits_text({"stage_commits": {"a" * 40: 3}}) == ""  # one commit: the start line says it
