"""The tiny bench of test_bench.py with every stage a Ray task on a local instance: the same summary and
per-episode rows as the in-process executor; a stage whose worker is killed mid-run is retried and the bench
completes; the in-process path never imports ray. The bench runs are slow-marked (`-m slow`): with the tiny base
they took about 5 minutes on a busy 2-core machine."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import pytest
import torch

from ppsmm.cli import main
from tests.test_bench import bench_args

ray = pytest.importorskip("ray", reason="the optional dependency ray (pip install 'ppsmm[ray]') is not installed")

KILLED_STAGE = "eval/phone/pps"


@pytest.fixture(scope="module")
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def in_process(tiny_base, tmp_path_factory):
    """The in-process bench at one torch thread, as each Ray stage runs with `--stage-cpus 1` (float reductions,
    hence the last bits of weights and cosines, depend on the thread count; `pretrain-base` changes it)."""
    out, threads = tmp_path_factory.mktemp("inprocess"), torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        assert main(bench_args(out, tiny_base)) == 0
    finally:
        torch.set_num_threads(threads)
    return out


def _kill_when_running(stage: str, killed: list[int], stop: threading.Event) -> None:
    """SIGKILL the Ray worker while it runs `stage` (Ray titles a busy worker `ray::<task name>`), once."""
    import psutil

    while not stop.is_set() and not killed:
        for proc in psutil.process_iter(["pid", "cmdline"]):
            if f"ppsmm-bench:{stage}" in " ".join(proc.info["cmdline"] or []):
                os.kill(proc.info["pid"], signal.SIGKILL)
                killed.append(proc.info["pid"])
                return
        time.sleep(0.02)


@pytest.fixture(scope="module")
def on_ray(tiny_base, tmp_path_factory, local_ray):
    out = tmp_path_factory.mktemp("ray")
    killed: list[int] = []
    stop = threading.Event()
    watcher = threading.Thread(target=_kill_when_running, args=(KILLED_STAGE, killed, stop), daemon=True)
    watcher.start()
    try:
        code = main(bench_args(out, tiny_base) + ["--executor", "ray", "--retries", "2", "--stage-cpus", "1"])
    finally:
        stop.set()
        watcher.join()
    return out, code, killed


def _episodes(out):
    return {p.name: {k: json.loads(p.read_text())[k] for k in ("successes", "success_rate", "per_episode", "seeds")}
            for p in sorted((out / "evals" / "phone").glob("*.json"))}


@pytest.mark.slow  # two tiny benches and a Ray instance: minutes on 2 cores (10-20 beside other work)
@pytest.mark.timeout(2400)
def test_ray_bench_matches_the_in_process_bench(in_process, on_ray):
    out, code, _ = on_ray
    assert code == 0
    ours, theirs = json.loads((out / "summary.json").read_text()), json.loads((in_process / "summary.json").read_text())
    assert ours["errors"] == {} and ours["pending"] == []
    for method, row in theirs["tasks"]["phone"]["methods"].items():
        got = ours["tasks"]["phone"]["methods"][method]
        assert {k: got[k] for k in ("success_rate", "ci95", "episodes")} == \
               {k: row[k] for k in ("success_rate", "ci95", "episodes")}, method
    assert ours["tasks"]["phone"]["gamma"] == theirs["tasks"]["phone"]["gamma"]
    assert ours["tasks"]["phone"]["budget"] == theirs["tasks"]["phone"]["budget"]
    assert ours["tasks"]["phone"]["alignment"] == theirs["tasks"]["phone"]["alignment"]  # floats, from the weights
    assert _episodes(out) == _episodes(in_process)  # every evaluation, episode by episode
    weights = sorted(p.relative_to(in_process) for p in (in_process / "runs").rglob("model/*.safetensors"))
    assert weights and all((out / w).read_bytes() == (in_process / w).read_bytes() for w in weights)


@pytest.mark.slow  # two tiny benches and a Ray instance: minutes on 2 cores (10-20 beside other work)
@pytest.mark.timeout(2400)
def test_a_stage_killed_mid_run_is_retried_and_the_bench_completes(on_ray):
    out, code, killed = on_ray
    assert killed, f"the watcher never saw {KILLED_STAGE} running"
    assert code == 0 and (out / "stages" / f"{KILLED_STAGE.replace('/', '__')}.json").exists()


@pytest.mark.slow  # two tiny benches and a Ray instance: minutes on 2 cores (10-20 beside other work)
@pytest.mark.timeout(2400)
def test_a_rerun_on_ray_skips_every_finished_stage(on_ray, tiny_base):
    out, _, _ = on_ray
    before = {p.name: p.stat().st_mtime_ns for p in (out / "stages").glob("*.json")}
    assert main(bench_args(out, tiny_base) + ["--executor", "ray"]) == 0
    assert {p.name: p.stat().st_mtime_ns for p in (out / "stages").glob("*.json")} == before


def test_every_eval_stage_waits_for_the_training_of_the_run_it_loads():
    from ppsmm.bench.stage_graph import dependencies, dependency_order

    names = ["data/phone", "train/phone/pps", "eval/phone/base", "eval/phone/pps", "eval/phone/pps-g1",
             "eval/phone/task-proxy@1", "eval/phone/pps-perturbed", "alignment/phone", "latency/phone/pps",
             "mystery/phone"]
    needs = dependencies(names)
    assert needs["train/phone/pps"] == ["data/phone"] and needs["eval/phone/base"] == ["data/phone"]
    for name in names[3:9]:
        assert needs[name] == ["data/phone", "train/phone/pps"], name
    assert needs["mystery/phone"] == names[:-1]  # unknown kind: everything planned before it
    analysis = ["data/phone", "train/phone/pps", "train/phone/specialist", "upper-bound/phone/pps-privileged",
                "first-chunk/phone", "cost/phone"]
    needs = dependencies(analysis)
    assert needs["upper-bound/phone/pps-privileged"] == ["data/phone", "train/phone/pps"]
    assert needs["first-chunk/phone"] == ["data/phone", "train/phone/pps", "train/phone/specialist"]
    assert needs["cost/phone"] == ["data/phone"]  # its one-step trainings are its own
    ablations = ["data/phone", "train/phone/pps", "train/phone/pps-no-tune", "train/phone/pps-no-vel"]
    needs = dependencies(ablations)  # pps-no-tune adopts PPS's reference (Method.adopts_stages)
    assert needs["train/phone/pps-no-tune"] == ["data/phone", "train/phone/pps"]
    assert needs["train/phone/pps-no-vel"] == ["data/phone"]
    assert dependencies(ablations[::3] + ablations[2:3])["train/phone/pps-no-tune"] == ["data/phone"]  # unplanned
    grasps = ["data/phone", "train/phone/pps", "eval/phone/task-proxy@1", "grasps/phone/task-proxy@1",
              "grasps/phone/base"]
    needs = dependencies(grasps)  # a grasp replay compares with its row's evaluation, so it waits for it
    assert needs["grasps/phone/task-proxy@1"] == ["data/phone", "train/phone/pps", "eval/phone/task-proxy@1"]
    assert needs["grasps/phone/base"] == ["data/phone"]  # its evaluation not planned: nothing more to wait on
    late = ["eval/phone/specialist-perturbed", "data/phone", "train/phone/specialist"]
    assert dependency_order(late, dependencies(late)) == ["data/phone", "train/phone/specialist",
                                                          "eval/phone/specialist-perturbed"]


def test_ppsmm_and_the_in_process_bench_do_not_import_ray():
    code = ("import sys, ppsmm, ppsmm.bench, ppsmm.bench.runner, ppsmm.commands.bench, ppsmm.commands.train; "
            "from ppsmm.commands.bench import build_executor; import argparse; "
            "assert build_executor(argparse.Namespace(device='cpu', retries=2, executor='inprocess', "
            "address=None, plugin=[], stage_cpus=1)) is None; "
            "assert 'ray' not in sys.modules, 'ray imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


@pytest.mark.slow  # a whole tiny bench in a fresh process
def test_the_in_process_bench_never_imports_ray(tiny_base, tmp_path):
    code = ("import sys; from ppsmm.cli import main; from tests.test_bench import bench_args; "
            f"assert main(bench_args({str(tmp_path / 'bench')!r}, {str(tiny_base)!r})) == 0; "
            "assert 'ray' not in sys.modules, 'ray imported'")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=os.path.dirname(os.path.dirname(__file__)),
                   timeout=900)
