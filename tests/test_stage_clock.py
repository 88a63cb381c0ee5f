"""A bench stage's recorded time counts every attempt: one that raised, one killed with SIGKILL (up to its last
heartbeat), not another key's; and `stage_seconds` corrects the training records from before the clock."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ppsmm.bench import stage_clock
from ppsmm.bench.ledger import Ledger
from ppsmm.bench.stage_clock import stage_seconds
from ppsmm.bench.status import stage_states
from ppsmm.checkpoint import read_json, write_json

ROOT = Path(__file__).resolve().parents[1]
STAGE = "train/phone/pps"
SLACK = 0.5  # seconds of scheduling noise allowed on a shared machine

# A bench process whose stage works until it is killed, its clock beating every 50 ms.
KILLED = """
import sys, time
from pathlib import Path
from ppsmm.bench import stage_clock
from ppsmm.bench.ledger import Ledger
stage_clock.HEARTBEAT_SECONDS = 0.05
Ledger(Path(sys.argv[1])).run(sys.argv[2], "k", lambda: time.sleep(120))
"""


@pytest.fixture(autouse=True)
def quick_heartbeat(monkeypatch):
    monkeypatch.setattr(stage_clock, "HEARTBEAT_SECONDS", 0.05)


def sleeps(seconds: float, fail: bool = False):
    def work() -> dict:
        time.sleep(seconds)
        if fail:
            raise RuntimeError("session clock ran out")
        return {"ok": True}
    return work


def test_an_uninterrupted_stage_is_one_attempt_and_leaves_no_clock(tmp_path: Path):
    ledger = Ledger(tmp_path)
    ledger.run(STAGE, "k", sleeps(0.2))
    record = ledger.record(STAGE)
    assert record["attempts"] == 1 and 0.2 <= record["seconds"] < 0.2 + SLACK
    assert not ledger.clock_path(STAGE).exists()


def test_a_stage_that_raised_counts_that_attempt_when_run_again(tmp_path: Path):
    ledger = Ledger(tmp_path)
    with pytest.raises(RuntimeError):
        ledger.run(STAGE, "k", sleeps(0.3, fail=True))
    left = read_json(ledger.clock_path(STAGE))
    assert left["key"] == "k" and left["attempts"] == 1 and left["alive"] - left["started"] >= 0.3
    ledger.run(STAGE, "k", sleeps(0.2))
    record = ledger.record(STAGE)
    assert record["attempts"] == 2 and 0.5 <= record["seconds"] < 0.5 + SLACK
    assert not ledger.clock_path(STAGE).exists()


def test_a_killed_stage_counts_up_to_its_last_heartbeat(tmp_path: Path):
    ledger = Ledger(tmp_path)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OPENBLAS_NUM_THREADS": "1"}
    victim = subprocess.Popen([sys.executable, "-c", KILLED, str(tmp_path), STAGE], cwd=ROOT, env=env)
    try:
        deadline = time.time() + 60  # the child's imports take a few seconds
        beat = None
        while time.time() < deadline and victim.poll() is None:
            clock = ledger.clock_path(STAGE)
            beat = read_json(clock) if clock.exists() else None
            if beat is not None and beat["alive"] - beat["started"] >= 0.3:  # several heartbeats in
                break
            time.sleep(0.05)
        assert victim.poll() is None and beat is not None, "the killed stage never wrote a heartbeat"
    finally:
        victim.send_signal(signal.SIGKILL)
        victim.wait(10)
    last = read_json(ledger.clock_path(STAGE))  # the heartbeat may have beaten again before the kill
    killed = last["alive"] - last["started"]
    assert killed >= 0.3
    ledger.run(STAGE, "k", sleeps(0.1))
    record = ledger.record(STAGE)
    assert record["attempts"] == 2 and killed + 0.1 <= record["seconds"] < killed + 0.1 + SLACK


def test_a_clock_of_another_key_is_not_counted(tmp_path: Path):
    ledger = Ledger(tmp_path)
    write_json(ledger.clock_path(STAGE), {"key": "old", "earlier_seconds": 5000.0, "attempts": 3,
                                          "started": time.time() - 900, "alive": time.time() - 100})
    ledger.run(STAGE, "new", sleeps(0.1))
    record = ledger.record(STAGE)
    assert record["attempts"] == 1 and record["seconds"] < 0.1 + SLACK


def test_a_rebuild_does_not_count_the_attempts_of_the_record_it_replaces(tmp_path: Path):
    ledger = Ledger(tmp_path)
    ledger.run(STAGE, "k", sleeps(0.1))
    # A kill between writing the record and removing its clock: the leftover predates the record.
    write_json(ledger.clock_path(STAGE), {"key": "k", "earlier_seconds": 0.0, "attempts": 1,
                                          "started": time.time() - 900, "alive": time.time() - 800})
    ledger.run(STAGE, "k", sleeps(0.1), outputs_present=lambda: False)
    record = ledger.record(STAGE)
    assert record["attempts"] == 1 and record["seconds"] < 0.1 + SLACK and "rebuilt_from" in record


def test_stage_seconds_takes_an_old_training_records_own_clock_when_larger(tmp_path: Path):
    old = {"key": "k", "seconds": 591.0, "result": {"train_seconds": 15989.0}}  # no `attempts`: before the clock
    assert stage_seconds(old) == 15989.0
    assert stage_seconds({"key": "k", "seconds": 8135.0, "result": {"train_seconds": 7945.0}}) == 8135.0
    assert stage_seconds({"key": "k", "seconds": 120.0, "result": {"success_rate": 0.5}}) == 120.0
    write_json(tmp_path / "stages" / "train__phone__pps.json", old)
    assert stage_states(Ledger(tmp_path), [STAGE])[0].seconds == 15989.0  # what `ppsmm bench --status` shows


def test_stage_seconds_leaves_out_a_stage_adopted_from_another_run():
    counts = {"m": {"steps": 20000, "seconds": 10970.0}}
    result = {"train_seconds": 18763.0, "adopted_stages": {"reference": "pps"},
              "stages": {"reference": {"machines": counts}, "task": {"machines": {"m": {"seconds": 7793.0}}}}}
    assert stage_seconds({"key": "k", "seconds": 7751.0, "result": result}) == pytest.approx(7793.0)
    unknown = {**result, "stages": {"reference": {"steps": 20000}}}  # before stages counted their machines
    assert stage_seconds({"key": "k", "seconds": 7751.0, "result": unknown}) == 7751.0
